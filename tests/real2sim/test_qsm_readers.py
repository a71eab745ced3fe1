"""Tests for the QSM readers: native CSV, TreeQSM TXT/MAT, rTwig CSV, AppleQSM MAT, dispatch."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from real2sim.matfile import load_mat
from real2sim.qsm import find_qsm_files, read_qsm
from real2sim.qsm_appleqsm import read_appleqsm_mat
from real2sim.qsm_native import NATIVE_COLUMNS, native_csv_text, native_csv_trees, read_native_csv, write_native_csv
from real2sim.qsm_treeqsm import read_rtwig_csv, read_treeqsm_mat, read_treeqsm_txt
from real2sim.skeleton import Axis, QSMFormatError, SkeletalSpheres

REALDATA = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
needs_realdata = pytest.mark.skipif(not REALDATA.is_dir(), reason="../shared/realdata is absent")
HEADER = ",".join(NATIVE_COLUMNS)


# ---------------------------------------------------------------- helpers


def axis(axis_id, parent, order, centers, radii) -> Axis:
    return Axis(axis_id, parent, order, np.asarray(centers, dtype=np.float64), np.asarray(radii, dtype=np.float64))


def line_axis(axis_id, parent, order, start, direction, n, r0, rng) -> Axis:
    """An axis of n spheres along direction from start, with full-precision jitter so repr matters."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    centers = np.asarray(start) + t * np.asarray(direction) + rng.normal(0, 1e-3, (n, 3))
    radii = r0 * (1.0 - 0.5 * t.ravel()) + rng.uniform(0, 1e-4, n)
    return axis(axis_id, parent, order, centers, radii)


def sample_tree(tree_id: str, seed: int) -> SkeletalSpheres:
    """Trunk 0, primaries 1-3, sub-branch 4 on branch 2; inserted child-first to test the ordering."""
    rng = np.random.default_rng(seed)
    trunk = line_axis(0, -1, 0, [0, 0, 0], [0, 0, 2.5], 6, 0.08, rng)
    trunk = axis(0, -1, 0, np.vstack([[0.0, -0.0, 0.0], trunk.centers_m[1:]]), trunk.radii_m)  # keep -0.0
    b1 = line_axis(1, 0, 1, trunk.centers_m[1], [1.2, 0, 0.3], 5, 0.03, rng)
    b2 = line_axis(2, 0, 1, trunk.centers_m[2], [-1.0, 0.4, 0.2], 4, 0.025, rng)
    b3 = line_axis(3, 0, 1, trunk.centers_m[3], [0.1, 1.1, 0.2], 3, 0.02, rng)
    b4 = line_axis(4, 2, 2, b2.centers_m[1], [0, 0.3, 0.3], 3, 0.01, rng)
    axes = {a.axis_id: a for a in (b4, b1, trunk, b3, b2)}
    return SkeletalSpheres(tree_id=tree_id, axes=axes)


def assert_topological(tree: SkeletalSpheres) -> None:
    seen = set()
    for a in tree.axes.values():
        assert a.is_trunk or a.parent_axis_id in seen, f"axis {a.axis_id} comes before its parent"
        seen.add(a.axis_id)


def bits(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype=np.float64).tobytes()


def write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


VALID_ROWS = [  # file lines 2..5: trunk 0 (rows 2-3), branch 1 on the trunk (rows 4-5)
    "t,0,-1,0,0,0,0,0,0.1",
    "t,0,-1,0,1,0,0,1,0.09",
    "t,1,0,1,0,0,0,0.5,0.05",
    "t,1,0,1,1,0.5,0,0.6,0.04",
]


def native_file(tmp_path: Path, rows: list[str], name: str = "tree.csv") -> Path:
    return write_lines(tmp_path / name, [HEADER, *rows])


def raises_with(path: Path, *fragments: str, reader=read_qsm) -> str:
    """Read path, expect QSMFormatError; check the message names the file and each fragment."""
    with pytest.raises(QSMFormatError) as info:
        reader(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    return message


# ---------------------------------------------------------------- 1. native round trip


def test_native_round_trip_is_exact(tmp_path):
    trees = [sample_tree("tree A", 1), sample_tree("orchard,row 3", 2)]
    path = tmp_path / "trees.csv"
    write_native_csv(path, trees)
    back = read_native_csv(path)
    assert [t.tree_id for t in back] == ["tree A", "orchard,row 3"]
    for original, read in zip(trees, back):
        assert set(read.axes) == set(original.axes) == {0, 1, 2, 3, 4}
        for axis_id, a in original.axes.items():
            b = read.axes[axis_id]
            assert (b.axis_id, b.parent_axis_id, b.order) == (a.axis_id, a.parent_axis_id, a.order)
            assert bits(b.centers_m) == bits(a.centers_m)
            assert bits(b.radii_m) == bits(a.radii_m)
        assert_topological(read)
        assert list(read.axes)[0] == 0 and read.trunk.axis_id == 0 and read.trunk.order == 0
        assert sorted(a.axis_id for a in read.primary_branches) == [1, 2, 3]
        assert [a.axis_id for a in read.children(2)] == [4]
        assert read.sphere_count == original.sphere_count == 6 + 5 + 4 + 3 + 3
    assert np.signbit(back[0].trunk.centers_m[0, 1])  # -0.0 survives the text round trip


def test_native_text_reads_back_as_the_file_does(tmp_path):
    # A built tree object keeps its spheres as this text; reading it must give the file's trees, bit for bit.
    trees = [sample_tree("tree A", 1)]
    write_native_csv(tmp_path / "tree.csv", trees)
    from_file, from_text = read_native_csv(tmp_path / "tree.csv")[0], native_csv_trees(native_csv_text(trees), "t")[0]
    for axis_id, a in from_file.axes.items():
        assert bits(from_text.axes[axis_id].centers_m) == bits(a.centers_m)
        assert bits(from_text.axes[axis_id].radii_m) == bits(a.radii_m)
    with pytest.raises(QSMFormatError, match=r"Tree\.001: row 2: x 'east' is not a number"):
        native_csv_trees(f"{HEADER}\nt,0,-1,0,0,east,0,0,0.1\n", "Tree.001")


def test_native_file_rows_run_base_to_tip(tmp_path):
    path = tmp_path / "trees.csv"
    write_native_csv(path, [sample_tree("a", 3)])
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == NATIVE_COLUMNS
    trunk_rows = [r for r in rows if r["axis_id"] == "0"]
    assert [int(r["index"]) for r in trunk_rows] == list(range(6))
    assert {(r["parent_axis_id"], r["order"]) for r in trunk_rows} == {("-1", "0")}


def test_native_reader_sorts_by_index_and_reorders_axes(tmp_path):
    rows = ["t,1,0,1,1,0.5,0,0.6,0.04", "t,1,0,1,0,0,0,0.5,0.05", "t,0,-1,0,1,0,0,1,0.09", "t,0,-1,0,0,0,0,0,0.1"]
    tree = read_qsm(native_file(tmp_path, rows), tree_id="renamed")[0]
    assert tree.tree_id == "renamed"
    assert list(tree.axes) == [0, 1]
    np.testing.assert_array_equal(tree.axes[1].centers_m, [[0, 0, 0.5], [0.5, 0, 0.6]])
    np.testing.assert_array_equal(tree.trunk.radii_m, [0.1, 0.09])


# ---------------------------------------------------------------- 2. real files


def polyline_distance(point: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> tuple[float, float]:
    """Distance from point to the polyline and the larger radius at the nearest segment."""
    a, b = centers[:-1], centers[1:]
    d = b - a
    t = np.clip(((point - a) * d).sum(axis=1) / np.maximum((d * d).sum(axis=1), 1e-30), 0.0, 1.0)
    dist = np.linalg.norm(point - (a + t[:, None] * d), axis=1)
    i = int(dist.argmin())
    return float(dist[i]), float(max(radii[i], radii[i + 1]))


def assert_children_start_on_parents(tree: SkeletalSpheres, slack_m: float = 0.02) -> None:
    for a in tree.axes.values():
        if a.is_trunk:
            continue
        parent = tree.axes[a.parent_axis_id]
        dist, radius = polyline_distance(a.centers_m[0], parent.centers_m, parent.radii_m)
        assert dist <= radius + slack_m, f"axis {a.axis_id} starts {dist:.3f} m from axis {parent.axis_id}"


@pytest.mark.realdata
@needs_realdata
def test_treeqsm_mat_coffeetree():
    path = REALDATA / "rtwig_coffeetree" / "QSM.mat"
    model = load_mat(path)["OptQSM"]
    cyl = {k: np.asarray(v) for k, v in model["cylinder"].items()}
    branch = cyl["branch"].ravel().astype(int)
    parent = cyl["parent"].ravel().astype(int)  # 1-based cylinder index, 0 = none
    position = cyl["PositionInBranch"].ravel()
    order = cyl["BranchOrder"].ravel().astype(int)
    assert branch.size == 1136
    expected_parent, expected_order, counts = {}, {}, {}
    for b in np.unique(branch).tolist():
        rows = np.flatnonzero(branch == b)
        first = rows[np.argmin(position[rows])]
        expected_parent[b] = int(branch[parent[first] - 1]) if parent[first] > 0 else -1
        expected_order[b] = int(order[first])
        counts[b] = rows.size
    assert len(counts) == 82

    tree = read_qsm(path)[0]
    assert tree.tree_id == "QSM"
    assert len(tree.axes) == 82 and set(tree.axes) == set(counts)
    assert tree.sphere_count == 1136 + 82
    assert tree.trunk.axis_id == 1 and tree.trunk.order == 0
    for b, a in tree.axes.items():
        assert (a.parent_axis_id, a.order, len(a)) == (expected_parent[b], expected_order[b], counts[b] + 1)
    # TreeQSM's own branch table agrees with the parents derived from cylinders.
    branch_parent = np.asarray(model["branch"]["parent"]).ravel().astype(int)
    assert all(branch_parent[b - 1] == max(p, 0) for b, p in expected_parent.items())
    assert len(tree.primary_branches) == sum(p == 1 for p in expected_parent.values()) == 14
    assert_topological(tree)
    assert_children_start_on_parents(tree)
    # The first trunk sphere is the first cylinder's start, with its radius.
    assert position[0] == 1 and branch[0] == 1
    np.testing.assert_array_equal(tree.trunk.centers_m[0], cyl["start"][0])
    assert tree.trunk.radii_m[0] == cyl["radius"].ravel()[0]
    assert read_treeqsm_mat(path, "coffee")[0].sphere_count == tree.sphere_count


def rtwig_columns(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header = [c.strip() for c in rows[0]]
    values = np.array([[float(x) for x in r] for r in rows[1:] if r], dtype=np.float64)
    return {name: values[:, i] for i, name in enumerate(header)}


@pytest.mark.realdata
@needs_realdata
def test_rtwig_csv_coffeetree_merges_continued_segments():
    path = REALDATA / "rtwig_coffeetree" / "QSM.csv"
    col = rtwig_columns(path)
    segment = col["segmentID"].astype(int)
    parent_segment = col["parentSegmentID"].astype(int)
    order = col["branchOrder"].astype(int)
    assert segment.size == 1149 and np.unique(segment).size == 133
    seg_order, seg_parent = {}, {}
    for s, p, o in zip(segment.tolist(), parent_segment.tolist(), order.tolist()):
        assert seg_order.setdefault(s, o) == o  # branchOrder is constant within a segment
        seg_parent[s] = p

    def root(s):  # follow parents while the order stays the same
        while seg_parent[s] in seg_order and seg_order[seg_parent[s]] == seg_order[s]:
            s = seg_parent[s]
        return s

    roots = {s: root(s) for s in seg_order}
    cylinders_per_axis = {}
    for s in segment.tolist():
        cylinders_per_axis[roots[s]] = cylinders_per_axis.get(roots[s], 0) + 1
    assert len(cylinders_per_axis) == 69

    tree = read_qsm(path)[0]
    assert len(tree.axes) == 69 and set(tree.axes) == set(cylinders_per_axis)
    assert tree.sphere_count == 1149 + 69
    assert tree.trunk.order == 0 and tree.trunk.axis_id == 0
    for axis_id, a in tree.axes.items():
        assert a.order == seg_order[axis_id]
        assert len(a) == cylinders_per_axis[axis_id] + 1
        if not a.is_trunk:
            assert a.order > tree.axes[a.parent_axis_id].order
    assert_topological(tree)
    assert_children_start_on_parents(tree)
    first = int(np.flatnonzero(col["parentID"] == -1)[0])
    np.testing.assert_array_equal(
        tree.trunk.centers_m[0], [col["startX"][first], col["startY"][first], col["startZ"][first]]
    )
    assert tree.trunk.radii_m[0] == col["radius"][first]


@pytest.mark.realdata
@needs_realdata
def test_treeqsm_txt_archi_tree():
    path = REALDATA / "archi" / "Tree_1_TreeQSM.txt"
    values = np.loadtxt(path)
    assert values.shape == (2271, 15)
    tree = read_treeqsm_txt(path)[0]
    assert len(tree.axes) == np.unique(values[:, 12]).size == 233
    assert tree.sphere_count == 2504
    assert tree.trunk.axis_id == 1 and tree.trunk.order == 0
    low, high = tree.bounds_m()
    assert 15.0 < high[2] - low[2] < 25.0
    assert_topological(tree)
    np.testing.assert_array_equal(tree.trunk.centers_m[0], values[0, 2:5])
    assert tree.trunk.radii_m[0] == values[0, 0]
    trunk_rows = np.flatnonzero(values[:, 12] == 1)
    last = trunk_rows[np.argmax(values[trunk_rows, 14])]
    np.testing.assert_allclose(tree.trunk.centers_m[-1], values[last, 2:5] + values[last, 1] * values[last, 5:8])
    assert len(tree.trunk) == trunk_rows.size + 1


# ---------------------------------------------------------------- synthetic TreeQSM / rTwig


def treeqsm_rows(columns: int = 15) -> np.ndarray:
    """Seven cylinders: trunk (branch 1: cyl 1-3), branch 2 on cyl 2 (cyl 4-5), branch 3 on cyl 4 (cyl 6-7)."""
    # radius length sx sy sz ax ay az parent extension added unmod branch [SurfCov mad] order position
    rows = [
        [0.10, 1.0, 0, 0, 0, 0, 0, 1, 0, 2, 0, 0.10, 1, 0, 1],
        [0.09, 1.0, 0, 0, 1, 0, 0, 1, 1, 3, 0, 0.09, 1, 0, 2],
        [0.08, 1.0, 0, 0, 2, 0, 0, 1, 2, 0, 0, 0.08, 1, 0, 3],
        [0.04, 0.5, 0.09, 0, 1.5, 1, 0, 0, 2, 5, 0, 0.04, 2, 1, 1],
        [0.03, 0.5, 0.59, 0, 1.5, 1, 0, 0, 4, 0, 0, 0.03, 2, 1, 2],
        [0.02, 0.25, 0.3, 0.04, 1.5, 0, 1, 0, 4, 7, 0, 0.02, 3, 2, 1],
        [0.01, 0.25, 0.3, 0.29, 1.5, 0, 1, 0, 6, 0, 0, 0.01, 3, 2, 2],
    ]
    values = np.array(rows, dtype=np.float64)
    if columns == 17:
        values = np.insert(values, [13, 13], [0.9, 0.001], axis=1)  # SurfCov, mad
    return values


def write_treeqsm_txt(path: Path, values: np.ndarray, lead: list[str] = ()) -> Path:
    return write_lines(path, [*lead, *("\t".join(repr(float(v)) for v in row) for row in values)])


@pytest.mark.parametrize("columns", [15, 17])
def test_treeqsm_txt_synthetic(tmp_path, columns):
    path = write_treeqsm_txt(tmp_path / "model.txt", treeqsm_rows(columns))
    tree = read_qsm(path)[0]
    assert tree.tree_id == "model"
    assert list(tree.axes) == [1, 2, 3]
    assert [(a.parent_axis_id, a.order, len(a)) for a in tree.axes.values()] == [(-1, 0, 4), (1, 1, 3), (2, 2, 3)]
    np.testing.assert_array_equal(tree.trunk.centers_m, [[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 0, 3]])
    np.testing.assert_array_equal(tree.trunk.radii_m, [0.10, 0.09, 0.08, 0.08])
    np.testing.assert_allclose(tree.axes[3].centers_m[-1], [0.3, 0.54, 1.5])


def test_treeqsm_txt_positions_order_cylinders(tmp_path):
    values = treeqsm_rows()[[0, 2, 1, 3, 4, 5, 6]]  # trunk cylinders 2 and 3 swapped in the file
    values[:, 8] = [0, 3, 1, 3, 4, 4, 6]  # parents renumbered to the new rows
    tree = read_treeqsm_txt(write_treeqsm_txt(tmp_path / "m.txt", values))[0]
    np.testing.assert_array_equal(tree.trunk.centers_m[:, 2], [0, 1, 2, 3])


def test_treeqsm_mat_synthetic(tmp_path):
    sio = pytest.importorskip("scipy.io")
    v = treeqsm_rows()
    cylinder = {
        "radius": v[:, [0]], "length": v[:, [1]], "start": v[:, 2:5], "axis": v[:, 5:8], "parent": v[:, [8]],
        "extension": v[:, [9]], "branch": v[:, [12]], "BranchOrder": v[:, [13]], "PositionInBranch": v[:, [14]],
    }
    path = tmp_path / "qsm.mat"
    sio.savemat(path, {"QSM": {"cylinder": cylinder}})
    tree = read_qsm(path)[0]
    assert [(a.axis_id, a.parent_axis_id, a.order, len(a)) for a in tree.axes.values()] == [
        (1, -1, 0, 4), (2, 1, 1, 3), (3, 2, 2, 3)
    ]
    del cylinder["BranchOrder"]
    sio.savemat(path, {"QSM": {"cylinder": cylinder}})
    raises_with(path, "lacks field(s) BranchOrder")


RTWIG_HEADER = (
    "ID,parentID,startX,startY,startZ,endX,endY,endZ,radius,length,segmentID,parentSegmentID,branchOrder,branchID"
)


def rtwig_lines() -> list[str]:
    """Segments: 0 trunk, 1 continues 0, 2 a branch on 0, 3 continues 2, 4 a sub-branch on 2."""
    rows = [  # ID parentID start end radius length seg parentSeg order branchID
        (0, -1, (0, 0, 0), (0, 0, 1), 0.1, 1, 0, -1, 0, 1),
        (1, 0, (0, 0, 1), (0, 0, 2), 0.09, 1, 0, -1, 0, 1),
        (2, 1, (0, 0, 2), (0, 0, 3), 0.08, 1, 1, 0, 0, 1),
        (3, 1, (0, 0, 2), (1, 0, 2), 0.04, 1, 2, 0, 1, 2),
        (4, 3, (1, 0, 2), (2, 0, 2), 0.03, 1, 3, 2, 1, 2),
        (5, 3, (1, 0, 2), (1, 1, 2), 0.02, 1, 4, 2, 2, 3),
        (6, 5, (1, 1, 2), (1, 2, 2), 0.01, 1, 4, 2, 2, 3),
    ]
    lines = [RTWIG_HEADER]
    for cid, pid, s, e, r, length, seg, pseg, order, bid in rows:
        lines.append(",".join(map(str, (cid, pid, *s, *e, r, length, seg, pseg, order, bid))))
    return lines


def test_rtwig_csv_synthetic_merges_segments(tmp_path):
    path = write_lines(tmp_path / "rtwig.csv", rtwig_lines())
    tree = read_qsm(path)[0]
    assert [(a.axis_id, a.parent_axis_id, a.order, len(a)) for a in tree.axes.values()] == [
        (0, -1, 0, 4), (2, 0, 1, 3), (4, 2, 2, 3)
    ]
    np.testing.assert_array_equal(tree.trunk.centers_m[:, 2], [0, 1, 2, 3])
    np.testing.assert_array_equal(tree.axes[2].radii_m, [0.04, 0.03, 0.03])


# ---------------------------------------------------------------- 3. AppleQSM


def cells(arrays) -> np.ndarray:
    out = np.empty(len(arrays), dtype=object)
    for i, a in enumerate(arrays):
        out[i] = np.asarray(a, dtype=np.float64)
    return out


def branch_points(start, direction, n) -> np.ndarray:
    return np.asarray(start, dtype=np.float64) + np.linspace(0, 1, n)[:, None] * np.asarray(direction, dtype=np.float64)


TRUNK_TOP_FIRST = np.column_stack([np.zeros(5), np.zeros(5), [2.0, 1.5, 1.0, 0.5, 0.0]])


def test_appleqsm_fusion_export(tmp_path):
    sio = pytest.importorskip("scipy.io")
    points = [branch_points([0, 0, 0.5], [0.8, 0, 0.2], 4), branch_points([0, 0, 1.0], [0, -0.7, 0.1], 6),
              branch_points([0, 0, 1.5], [-0.5, 0.5, 0], 3)]
    radii = [np.linspace(0.03, 0.01, len(p))[:, None] for p in points]
    p = {
        "branch_pts_list": cells(points), "branch_pts_radius_list": cells(radii),
        "trunk_cpc_optimized_center": TRUNK_TOP_FIRST, "trunk_cpc_optimized_radius": np.array([[5.0, 6, 7, 8, 9]]).T / 100,
    }
    path = tmp_path / "apple_fusion.mat"
    sio.savemat(path, {"P": p})
    tree = read_qsm(path)[0]
    assert tree.tree_id == "apple_fusion"
    assert list(tree.axes) == [0, 1, 2, 3]
    assert tree.trunk.axis_id == 0 and tree.trunk.order == 0
    np.testing.assert_array_equal(tree.trunk.centers_m[:, 2], [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_array_equal(tree.trunk.radii_m, [0.09, 0.08, 0.07, 0.06, 0.05])  # radii follow their centres
    assert [(a.parent_axis_id, a.order) for a in tree.primary_branches] == [(0, 1)] * 3
    for k, (pts, r) in enumerate(zip(points, radii), start=1):
        np.testing.assert_array_equal(tree.axes[k].centers_m, pts)
        np.testing.assert_array_equal(tree.axes[k].radii_m, r.ravel())
    assert read_appleqsm_mat(path, "x")[0].sphere_count == 5 + 4 + 6 + 3


def skeleton_struct(radii: np.ndarray) -> dict:
    sizes = [4, 5, 3]
    centers = np.vstack([branch_points([0, 0, z], [0.6, 0.1, 0.1], n) for z, n in zip([0.4, 0.9, 1.4], sizes)])
    return {
        "primary_branch_center": centers, "primary_branch_radius": radii[:, None],
        "primary_center_size": np.array(sizes, dtype=np.float64)[:, None],
        "coarse_main_trunk_pts": TRUNK_TOP_FIRST, "trunk_radius": 0.07,
    }


def test_appleqsm_skeleton_fills_nan_radii(tmp_path):
    sio = pytest.importorskip("scipy.io")
    nan = np.nan
    radii = np.array([nan, 0.03125, nan, 0.0625,  # branch 1: nearest at the start, linear inside
                      0.0625, nan, nan, nan, 0.03125,  # branch 2: linear over three gaps
                      0.015625, 0.0078125, nan])  # branch 3: nearest at the end
    path = tmp_path / "apple_skeleton.mat"
    sio.savemat(path, {"P": skeleton_struct(radii)})
    tree = read_qsm(path)[0]
    assert [(a.axis_id, a.parent_axis_id, a.order, len(a)) for a in tree.axes.values()] == [
        (0, -1, 0, 5), (1, 0, 1, 4), (2, 0, 1, 5), (3, 0, 1, 3)
    ]
    np.testing.assert_array_equal(tree.trunk.centers_m[:, 2], [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_array_equal(tree.trunk.radii_m, np.full(5, 0.07))
    np.testing.assert_array_equal(tree.axes[1].radii_m, [0.03125, 0.03125, 0.046875, 0.0625])
    np.testing.assert_array_equal(tree.axes[2].radii_m, [0.0625, 0.0546875, 0.046875, 0.0390625, 0.03125])
    np.testing.assert_array_equal(tree.axes[3].radii_m, [0.015625, 0.0078125, 0.0078125])
    np.testing.assert_array_equal(tree.axes[2].centers_m[0], [0, 0, 0.9])


@pytest.mark.parametrize("flavour", ["skeleton", "fusion"])
def test_appleqsm_branch_without_radius(tmp_path, flavour):
    sio = pytest.importorskip("scipy.io")
    radii = np.array([0.02] * 4 + [np.nan] * 5 + [0.01] * 3)
    p = skeleton_struct(radii)
    if flavour == "fusion":
        sizes = [4, 5, 3]
        bounds = np.cumsum([0, *sizes])
        p = {
            "branch_pts_list": cells([p["primary_branch_center"][a:b] for a, b in zip(bounds, bounds[1:])]),
            "branch_pts_radius_list": cells([radii[a:b, None] for a, b in zip(bounds, bounds[1:])]),
            "coarse_main_trunk_pts": TRUNK_TOP_FIRST, "trunk_radius": 0.07,
        }
    path = tmp_path / "apple.mat"
    sio.savemat(path, {"P": p})
    raises_with(path, "primary branch 2", "no valid radius")


# ---------------------------------------------------------------- 4. malformed inputs


def replace(rows: list[str], index: int, field: int, value: str) -> list[str]:
    rows = list(rows)
    parts = rows[index].split(",")
    parts[field] = value
    rows[index] = ",".join(parts)
    return rows


@pytest.mark.parametrize(
    "rows, fragments",
    [
        (replace(VALID_ROWS, 2, 5, "nan"), ["row 4:", "NaN"]),
        (replace(VALID_ROWS, 0, 7, "inf"), ["row 2:", "infinite"]),
        (replace(VALID_ROWS, 3, 8, "0"), ["row 5:", "radius 0 is not positive"]),
        (replace(VALID_ROWS, 1, 8, "-0.01"), ["row 3:", "radius -0.01 is not positive"]),
        (VALID_ROWS + ["t,2,0,1,0,0,0,0.7,0.03"], ["row 6:", "axis 2 has 1 sphere", "at least 2"]),
        (replace(replace(VALID_ROWS, 2, 2, "7"), 3, 2, "7"), ["row 4:", "axis 1 names unknown parent axis 7"]),
        (replace(VALID_ROWS, 3, 2, "5"), ["row 5:", "parent_axis_id differs"]),
        (replace(VALID_ROWS, 3, 4, "0"), ["row 5:", "index 0 repeats in axis 1"]),
        (
            replace(replace(VALID_ROWS, 2, 2, "2"), 3, 2, "2") + ["t,2,1,1,0,0,0,0.7,0.03", "t,2,1,1,1,0,1,0.7,0.03"],
            ["row 4:", "axis 1 is part of a parent cycle"],
        ),
        (replace(replace(VALID_ROWS, 2, 2, "-1"), 3, 2, "-1"), ["row 4:", "tree 't' has 2 trunk axes"]),
        (replace(replace(VALID_ROWS, 0, 2, "3"), 1, 2, "3"), ["tree 't' has 0 trunk axes"]),
        (replace(VALID_ROWS, 1, 6, "abc"), ["row 3:", "y 'abc' is not a number"]),
        (replace(VALID_ROWS, 2, 1, "1.5"), ["row 4:", "axis_id '1.5' is not an integer"]),
        (replace(VALID_ROWS, 1, 0, " "), ["row 3:", "tree_id is empty"]),
        (VALID_ROWS[:2] + ["t,1,0,1,0,0,0,0.5"] + VALID_ROWS[3:], ["row 4:", "8 fields; expected 9"]),
        (VALID_ROWS[:2] + ["t,1,0,1,0,0,0,0.5,0.05,9"] + VALID_ROWS[3:], ["row 4:", "10 fields; expected 9"]),
        ([], ["header but no spheres"]),
    ],
)
def test_native_malformed(tmp_path, rows, fragments):
    path = native_file(tmp_path, rows, "bad_tree.csv")
    raises_with(path, *fragments)
    raises_with(path, *fragments, reader=read_native_csv)


def test_native_rows_count_blank_lines(tmp_path):
    path = write_lines(tmp_path / "gaps.csv", [HEADER, VALID_ROWS[0], "", VALID_ROWS[1], VALID_ROWS[2],
                                               VALID_ROWS[3].replace("0.04", "nan")])
    raises_with(path, "row 6:", "NaN")


def test_cycle_reports_an_axis_on_the_cycle(tmp_path):
    # Axis 3 hangs from the cycle 1 <-> 2 and comes first in the file; the message must not call it a cycle member.
    rows = VALID_ROWS[:2] + [
        "t,3,1,2,0,0,0,0.7,0.03", "t,3,1,2,1,0,1,0.7,0.03",  # rows 4-5
        "t,1,2,1,0,0,0,0.5,0.05", "t,1,2,1,1,0.5,0,0.6,0.04",  # rows 6-7
        "t,2,1,1,0,0,0,0.7,0.03", "t,2,1,1,1,0,1,0.7,0.03",  # rows 8-9
    ]
    raises_with(native_file(tmp_path, rows), "row 6: axis 1 is part of a parent cycle")


def test_native_millimetres(tmp_path):
    tree = sample_tree("apple", 4)
    metres = tmp_path / "metres.csv"
    write_native_csv(metres, [tree])
    assert read_qsm(metres)[0].sphere_count == tree.sphere_count
    scaled = SkeletalSpheres("apple", {
        k: axis(a.axis_id, a.parent_axis_id, a.order, a.centers_m * 1000, a.radii_m * 1000) for k, a in tree.axes.items()
    })
    path = tmp_path / "millimetres.csv"
    write_native_csv(path, [scaled])
    raises_with(path, "tree 'apple'", "look like millimetres")


def test_native_millimetre_radii_alone(tmp_path):
    rows = [r.rsplit(",", 1)[0] + "," + str(float(r.rsplit(",", 1)[1]) * 1000) for r in VALID_ROWS]
    raises_with(native_file(tmp_path, rows), "largest radius 100", "look like millimetres")


@pytest.mark.parametrize("text", ["", "\n", "tree,axis,parent,order,index,x,y,z,radius\n", "x y z\n0 0 0\n"])
def test_native_reader_rejects_bad_header(tmp_path, text):
    path = tmp_path / "header.csv"
    path.write_text(text)
    raises_with(path, "row 1:", reader=read_native_csv)
    raises_with(path, "row 1:", "header")


def test_treeqsm_txt_nan_radius_names_the_line(tmp_path):
    values = treeqsm_rows()
    values[4, 0] = np.nan  # cylinder 5, written on line 7 after a comment and a blank line
    path = write_treeqsm_txt(tmp_path / "nan.txt", values, lead=["# TreeQSM export", ""])
    raises_with(path, "row 7:", "NaN")


def test_treeqsm_txt_parent_out_of_range(tmp_path):
    values = treeqsm_rows()
    values[5, 8] = 99
    raises_with(write_treeqsm_txt(tmp_path / "parent.txt", values), "row 6:", "parent cylinder 99 does not exist")
    values[5, 8] = -2
    raises_with(write_treeqsm_txt(tmp_path / "negative.txt", values), "row 6:", "parent cylinder -2 does not exist")


def test_treeqsm_txt_radius_not_positive(tmp_path):
    values = treeqsm_rows()
    values[2, 0] = 0.0
    raises_with(write_treeqsm_txt(tmp_path / "zero.txt", values), "row 3:", "radius 0 is not positive")


def test_treeqsm_txt_column_counts(tmp_path):
    values = np.insert(treeqsm_rows(), 13, 0.5, axis=1)
    assert values.shape[1] == 16
    raises_with(write_treeqsm_txt(tmp_path / "sixteen.txt", values, lead=[""]), "row 2:", "16 columns", "15 or 17")
    lines = ["\t".join(map(str, row)) for row in treeqsm_rows()]
    lines[3] = "\t".join(lines[3].split("\t")[:14])
    raises_with(write_lines(tmp_path / "ragged.txt", lines), "row 4:", "14 columns where row 1 has 15")
    lines = ["\t".join(map(str, row)) for row in treeqsm_rows()]
    lines[2] = lines[2].replace("0.08", "eight", 1)
    raises_with(write_lines(tmp_path / "text.txt", lines), "row 3:", "non-numeric field")
    raises_with(write_lines(tmp_path / "empty.txt", ["# nothing", ""]), "no cylinder rows")


def test_treeqsm_txt_one_cylinder_branch_is_valid(tmp_path):
    # A one-cylinder branch still gives 2 spheres (start and end).
    values = treeqsm_rows()[:4]
    tree = read_treeqsm_txt(write_treeqsm_txt(tmp_path / "short.txt", values))[0]
    assert len(tree.axes[2]) == 2


def test_rtwig_csv_missing_column(tmp_path):
    lines = rtwig_lines()
    lines[0] = lines[0].replace(",radius,", ",r,")
    path = write_lines(tmp_path / "rtwig.csv", lines)
    raises_with(path, "row 1:", "header lacks column(s) radius", reader=read_rtwig_csv)
    raises_with(path, "row 1:", "header lacks column(s) radius")  # read_qsm names the column too


def test_rtwig_csv_bad_rows(tmp_path):
    lines = rtwig_lines()
    lines[4] = lines[4].replace("3,1,", "3,42,", 1)  # cylinder 3 on line 5 names parent 42
    raises_with(write_lines(tmp_path / "parent.csv", lines), "row 5:", "parent cylinder 42 does not exist")
    lines = rtwig_lines()
    lines[6] = lines[6].replace("5,3,", "4,3,", 1)
    raises_with(write_lines(tmp_path / "repeat.csv", lines), "row 7:", "cylinder ID 4 repeats")
    lines = rtwig_lines()
    lines[3] = lines[3].replace("0.08", "NaN")
    raises_with(write_lines(tmp_path / "nan.csv", lines), "row 4:", "NaN")


def test_not_a_mat_file(tmp_path):
    path = tmp_path / "fake.mat"
    path.write_bytes(b"this is not a MAT-file at all")
    raises_with(path, "not a MAT-file")
    raises_with(path, "not a MAT-file", reader=read_treeqsm_mat)
    raises_with(path, "not a MAT-file", reader=read_appleqsm_mat)


def test_mat_without_a_model(tmp_path):
    sio = pytest.importorskip("scipy.io")
    path = tmp_path / "other.mat"
    sio.savemat(path, {"points": np.zeros((3, 3))})
    raises_with(path, "no struct with a 'cylinder' field")
    raises_with(path, "no AppleQSM struct P", reader=read_appleqsm_mat)


def test_unknown_suffix_and_missing_file(tmp_path):
    path = tmp_path / "tree.ply"
    path.write_text("ply\n")
    raises_with(path, "unknown QSM suffix '.ply'")
    raises_with(tmp_path / "absent.csv", "no such file")


# ---------------------------------------------------------------- 5. find_qsm_files


def test_find_qsm_files(tmp_path):
    native = ",".join(NATIVE_COLUMNS) + "\n"
    treeqsm_row = " ".join(["1"] * 15) + "\n"
    contents = {
        "b.txt": treeqsm_row, "a.csv": native, "sub/c.mat": "", "sub/D.CSV": native,
        "notes.md": "", "cloud.las": "", "scan.ply": "", "sub/x.xyz": "",
        "cloud.txt": "0.1 0.2 0.3\n", "points.csv": "x,y,z\n0,0,0\n",  # scans beside their QSM
    }
    for name, text in contents.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    found = find_qsm_files(tmp_path)
    assert found == [tmp_path / "a.csv", tmp_path / "b.txt", tmp_path / "sub" / "D.CSV", tmp_path / "sub" / "c.mat"]
    assert find_qsm_files(tmp_path / "a.csv") == [tmp_path / "a.csv"]
    assert find_qsm_files(tmp_path / "cloud.txt") == [tmp_path / "cloud.txt"]  # named files are taken as given
    assert find_qsm_files(str(tmp_path / "sub")) == [tmp_path / "sub" / "D.CSV", tmp_path / "sub" / "c.mat"]


def test_find_qsm_files_errors(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(QSMFormatError, match="holds no QSM file"):
        find_qsm_files(empty)
    (empty / "readme.md").write_text("")
    with pytest.raises(QSMFormatError, match="holds no QSM file"):
        find_qsm_files(empty)
    with pytest.raises(QSMFormatError, match="no such file or folder"):
        find_qsm_files(tmp_path / "missing")


def test_csv_with_an_unknown_header_is_refused(tmp_path):
    path = write_lines(tmp_path / "points.csv", ["x,y,z", "0,0,0"])
    raises_with(path, "row 1:", "neither the native skeletal-sphere header nor rTwig")
