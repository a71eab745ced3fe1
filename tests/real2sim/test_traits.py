"""Tests for real2sim.traits: AppleQSM's traits on synthetic tapered branches on a trunk (the generated
dataset's ground truth is measured in tests/headless/test_dataset_cli.py)."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from real2sim.io_points import write_pcd
from real2sim.polyline import arc_length_m
from real2sim.traits import (
    TraitOptions,
    fit_circle_cpc,
    main,
    measure_branch,
    ransac_line,
    trunk_diameter_mm,
    whittaker_smooth,
)

TRAITS = ("diameter_mm", "crotch_angle_deg", "length_cm", "height_cm")


def _rotation_to(d: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) taking +z to the unit vector d."""
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, d), float(z @ d)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def scene(angle_deg=45.0, azimuth_deg=30.0, height=0.8, r0=0.010, taper=0.003, length=0.5, trunk_r=0.04,
          trunk_h=2.0, tilt_deg=0.0, n_branch=16000, n_trunk=30000, noise=0.0, ghosts=0.0, hole=False, seed=0):
    """A tapered cylinder branch (radius r0 - taper s) from the axis of a trunk cylinder at angle_deg from it.

    Surface points only, as a scan sees them: branch surface inside the trunk and trunk
    surface inside the branch are gone; the branch cloud keeps the trunk patch within 2
    trunk radii of the junction (as a dataset sample does). The whole scene leans tilt_deg.
    """
    rng = np.random.default_rng(seed)
    a, az = math.radians(angle_deg), math.radians(azimuth_deg)
    b = np.array([math.sin(a) * math.cos(az), math.sin(a) * math.sin(az), math.cos(a)])
    j = np.array([0.0, 0.0, height])
    s = rng.uniform(0, length, n_branch)
    th = rng.uniform(0, 2 * math.pi, n_branch)
    r = r0 - taper * s + (rng.normal(0, noise, n_branch) if noise else 0.0)
    branch = j + np.column_stack([r * np.cos(th), r * np.sin(th), s]) @ _rotation_to(b).T
    keep = np.hypot(branch[:, 0], branch[:, 1]) > trunk_r
    s_emerge = trunk_r / math.sin(a)
    if hole:  # a 85-degree gap in the ring where the diameter is measured
        keep &= ~((s > s_emerge + 0.005) & (s < s_emerge + 0.06) & (th > 0.5) & (th < 2.0))
    branch = branch[keep]
    zt, tt = rng.uniform(0, trunk_h, n_trunk), rng.uniform(0, 2 * math.pi, n_trunk)
    trunk = np.column_stack([trunk_r * np.cos(tt), trunk_r * np.sin(tt), zt])
    rel = trunk - j
    along = rel @ b
    perp = np.linalg.norm(rel - np.outer(along, b), axis=1)
    trunk = trunk[~((along > 0) & (along < length) & (perp < r0 - taper * np.clip(along, 0, None)))]
    cloud = np.vstack([branch, trunk[np.linalg.norm(trunk - j, axis=1) < 2 * trunk_r]])
    if ghosts:
        lo, hi = cloud.min(axis=0) - 0.03, cloud.max(axis=0) + 0.03
        cloud = np.vstack([cloud, rng.uniform(lo, hi, (int(ghosts * len(cloud)), 3))])
    lean = _rotation_to(np.array([math.sin(math.radians(tilt_deg)), 0.0, math.cos(math.radians(tilt_deg))]))
    axis = np.column_stack([np.zeros(41), np.zeros(41), np.linspace(0, trunk_h, 41)])
    s_skel = np.linspace(0, length, 100)
    return dict(
        cloud=cloud @ lean.T, trunk=trunk @ lean.T, trunk_axis=axis @ lean.T, trunk_radii=np.full(41, trunk_r),
        junction=lean @ j, direction=lean @ b, trunk_up=lean @ np.array([0.0, 0.0, 1.0]),
        skeleton=(j + np.outer(s_skel, b)) @ lean.T, skeleton_radii=r0 - taper * s_skel,
        diameter_mm=2000 * (r0 - taper * s_emerge), length_cm=100 * length, height_cm=100 * height,
    )


def _no_nan(traits) -> None:
    for name in TRAITS:
        value = getattr(traits, name)
        assert value is None or math.isfinite(value), name
        assert (value is None) == (name in traits.reasons), (name, value, traits.reasons)


# --------------------------------------------------------------------------- building blocks

def test_circle_fit_rejects_outliers_and_partial_arcs_stay_unbiased():
    rng = np.random.default_rng(1)
    th = rng.uniform(0, math.pi, 200)  # half a ring, as one scanner side sees it
    ring = np.column_stack([0.01 * np.cos(th) + 0.3, 0.01 * np.sin(th) - 0.2])
    junk = rng.uniform(-0.03, 0.03, (30, 2)) + [0.3, -0.2]
    centre, radius, inliers = fit_circle_cpc(np.vstack([ring, junk]))
    assert abs(radius - 0.01) < 1e-4
    assert np.linalg.norm(centre - [0.3, -0.2]) < 1e-4
    assert inliers[:200].all()


def test_circle_consensus_scores_every_trial_as_the_loop_over_trials_does():
    from geometry_reference import circle_consensus_loop

    from real2sim.traits import _circle_consensus

    rng = np.random.default_rng(7)
    clouds = []
    for n in (3, 5, 12, 60, 400):
        th = rng.uniform(0, rng.uniform(0.5, 2 * math.pi), n)
        radius = rng.uniform(0.003, 0.05)
        ring = np.column_stack([radius * np.cos(th), radius * np.sin(th)]) + rng.normal(0, 0.0005, (n, 2))
        clouds += [ring, np.vstack([ring, rng.uniform(-0.06, 0.06, (n // 3 + 1, 2))])]
    clouds += [np.column_stack([np.linspace(0, 1, 30), np.zeros(30)]),  # collinear: no circle
               np.column_stack([np.linspace(0, 1, 30), 1e-9 * rng.normal(size=30)]),  # nearly: no real circle
               np.repeat([[0.1, 0.2]], 10, axis=0)]  # one place
    fallbacks = 0
    for cloud in clouds:
        expected, got = circle_consensus_loop(cloud), _circle_consensus(cloud)
        assert (expected is None) == (got is None)
        if expected is not None:
            np.testing.assert_array_equal(got, expected)
            fallbacks += int(got.all())
    assert fallbacks < len(clouds) // 2  # mostly a consensus subset, not the all-points fallback


def test_circle_fit_of_a_line_or_too_few_points_is_none():
    assert fit_circle_cpc(np.column_stack([np.linspace(0, 1, 50), np.zeros(50)])) is None
    assert fit_circle_cpc(np.array([[0.0, 1.0], [1.0, 0.0], [-1.0, 0.0]])) is None


def test_ransac_line_keeps_inliers_and_a_single_point_has_none():
    pts = np.column_stack([np.zeros(10), np.zeros(10), np.linspace(0, 1, 10)])
    pts[3] += [0.1, 0, 0]
    point, direction, inliers = ransac_line(pts, 0.01)
    assert abs(abs(direction[2]) - 1) < 1e-9 and not inliers[3] and inliers.sum() == 9
    assert ransac_line(np.zeros((1, 3)), 0.01) is None
    assert ransac_line(np.zeros((5, 3)), 0.01) is None


def test_whittaker_fills_gaps_and_keeps_lines():
    y = np.linspace(1, 2, 20)
    w = np.ones(20)
    w[5:9] = 0
    assert np.allclose(whittaker_smooth(np.where(w > 0, y, 99.0), w, 5.0), y, atol=1e-9)


# --------------------------------------------------------------------------- synthetic branches

@pytest.mark.parametrize("angle", [30.0, 45.0, 90.0, 120.0])
@pytest.mark.parametrize("trunk_kind", ["points", "axis"])
def test_clean_branch_traits(angle, trunk_kind):
    sc = scene(angle_deg=angle)
    kwargs = (dict(trunk_points_m=sc["trunk"]) if trunk_kind == "points"
              else dict(trunk_axis_m=sc["trunk_axis"], trunk_radii_m=sc["trunk_radii"]))
    traits = measure_branch(sc["cloud"], **kwargs)
    _no_nan(traits)
    assert traits.reasons == {}
    assert abs(traits.diameter_mm - sc["diameter_mm"]) < 0.5
    assert abs(traits.crotch_angle_deg - angle) < 1.0
    assert abs(traits.length_cm - sc["length_cm"]) < 0.01 * sc["length_cm"]
    assert abs(traits.height_cm - sc["height_cm"]) < 1.0
    assert traits.method["skeleton"].startswith("estimated")


@pytest.mark.parametrize("angle", [45.0, 90.0, 120.0])
def test_noisy_branch_with_ghosts_and_a_hole(angle):
    sc = scene(angle_deg=angle, noise=0.002, ghosts=0.10, hole=True, seed=3)
    traits = measure_branch(sc["cloud"], trunk_points_m=sc["trunk"])
    _no_nan(traits)
    assert abs(traits.diameter_mm - sc["diameter_mm"]) < 2.0
    assert abs(traits.crotch_angle_deg - angle) < 3.0
    assert abs(traits.length_cm - sc["length_cm"]) < 0.01 * sc["length_cm"] + 0.5  # noise blurs the tip
    assert abs(traits.height_cm - sc["height_cm"]) < 1.0


def test_given_skeleton_is_used():
    sc = scene(angle_deg=60.0)
    traits = measure_branch(sc["cloud"], sc["skeleton"], sc["skeleton_radii"], trunk_axis_m=sc["trunk_axis"],
                            trunk_radii_m=sc["trunk_radii"])
    assert traits.method["skeleton"].startswith("given")
    assert abs(traits.diameter_mm - sc["diameter_mm"]) < 0.5
    assert abs(traits.crotch_angle_deg - 60.0) < 1.0
    assert abs(traits.length_cm - 50.0) < 0.5
    assert abs(traits.height_cm - 80.0) < 1.0
    assert np.allclose(traits.junction_m, sc["junction"])


@pytest.mark.parametrize("tilt", [0.0, 12.0])
@pytest.mark.parametrize("angle", [45.0, 120.0])
def test_trunk_centres_listed_top_down_give_the_same_angle(angle, tilt):
    sc = scene(angle_deg=angle, tilt_deg=tilt, azimuth_deg=0.0)
    up = measure_branch(sc["cloud"], trunk_axis_m=sc["trunk_axis"], trunk_radii_m=sc["trunk_radii"])
    down = measure_branch(sc["cloud"], trunk_axis_m=sc["trunk_axis"][::-1], trunk_radii_m=sc["trunk_radii"][::-1])
    for traits in (up, down):
        assert abs(traits.crotch_angle_deg - angle) < 1.0
    # Unoriented, a top-down trunk gives 180 - angle; the published z-only flip is wrong when it leans.
    t_down = -sc["trunk_up"]
    b = sc["direction"]
    raw = math.degrees(math.atan2(np.linalg.norm(np.cross(t_down, b)), t_down @ b))
    assert abs(raw - (180.0 - angle)) < 1e-6
    if tilt:
        z_only = t_down * [1, 1, -1]
        bug = math.degrees(math.atan2(np.linalg.norm(np.cross(z_only, b)), z_only @ b))
        assert abs(bug - angle) > 3.0


def test_a_given_skeleton_shorter_than_a_quarter_spacing_is_measured_not_a_crash():
    # An untrained model's skeleton can collapse to a millimetre; the slices still see the branch.
    sc = scene(angle_deg=50.0)
    stub = sc["skeleton"][:1] + np.outer([0.0, 0.001], sc["direction"])
    assert arc_length_m(stub)[-1] < TraitOptions().spacing_m / 4
    traits = measure_branch(sc["cloud"], skeleton_centres_m=stub, trunk_axis_m=sc["trunk_axis"],
                            junction_m=sc["junction"])
    _no_nan(traits)
    assert "given (2 centres)" in traits.method["skeleton"]


def test_radii_above_half_the_trunk_radius_are_rejected():
    sc = scene(angle_deg=90.0, r0=0.025, taper=0.0, trunk_r=0.04)  # 25 mm > 20 mm = half the trunk radius
    traits = measure_branch(sc["cloud"], trunk_axis_m=sc["trunk_axis"], trunk_radii_m=sc["trunk_radii"])
    assert traits.diameter_mm is None and "above half the trunk radius" in traits.reasons["diameter_mm"]
    kept = measure_branch(sc["cloud"], trunk_axis_m=sc["trunk_axis"], trunk_radii_m=sc["trunk_radii"],
                          options=TraitOptions(max_trunk_radius_fraction=None))
    assert abs(kept.diameter_mm - 50.0) < 0.5


def test_base_option_extrapolates_the_taper():
    sc = scene(angle_deg=30.0, taper=0.02)  # steep taper: AppleQSM's samples sit 5 cm past the surface
    apple = measure_branch(sc["cloud"], trunk_axis_m=sc["trunk_axis"], trunk_radii_m=sc["trunk_radii"])
    base = measure_branch(sc["cloud"], trunk_axis_m=sc["trunk_axis"], trunk_radii_m=sc["trunk_radii"],
                          options=TraitOptions(diameter_method="base"))
    assert abs(base.diameter_mm - sc["diameter_mm"]) < abs(apple.diameter_mm - sc["diameter_mm"])


def test_three_points_cannot_be_measured():
    traits = measure_branch(np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0.1]]))
    _no_nan(traits)
    assert all(getattr(traits, name) is None for name in TRAITS)
    assert "only 3 points" in traits.reasons["diameter_mm"]


def test_a_line_of_points_cannot_be_measured():
    line = np.column_stack([np.linspace(0, 0.5, 500), np.zeros(500), np.zeros(500)])
    traits = measure_branch(line, trunk_axis_m=[[0, 0, 0], [0, 0, 1.0]], trunk_radii_m=[0.03, 0.03])
    _no_nan(traits)
    assert traits.diameter_mm is None and "circle" in traits.reasons["diameter_mm"]
    same = measure_branch(np.zeros((50, 3)))
    _no_nan(same)
    assert "degenerate" in same.reasons["diameter_mm"]


def test_degenerate_trunk_and_no_trunk_give_reasons():
    sc = scene(angle_deg=90.0)
    alone = measure_branch(sc["cloud"])
    _no_nan(alone)
    assert alone.reasons["crotch_angle_deg"] == "no trunk given" and alone.diameter_mm is not None
    point = measure_branch(sc["cloud"], trunk_axis_m=np.tile([0.0, 0.0, 0.8], (5, 1)))
    _no_nan(point)
    assert "degenerate line" in point.reasons["crotch_angle_deg"]


def test_trunk_diameter():
    sc = scene(angle_deg=90.0, n_trunk=60000)
    result = trunk_diameter_mm(sc["trunk"], height_m=0.3)
    assert abs(result.diameter_mm - 80.0) < 1.0 and result.reason == ""
    few = trunk_diameter_mm(sc["trunk"][:5])
    assert few.diameter_mm is None and "only 5" in few.reason


def test_cli_writes_the_csv(tmp_path):
    sc = scene(angle_deg=60.0)
    write_pcd(tmp_path / "tree_007_b003.pcd", sc["cloud"])
    write_pcd(tmp_path / "tree_007_b004.pcd", sc["cloud"][:3])
    write_pcd(tmp_path / "trunk.pcd", sc["trunk"])
    out = tmp_path / "traits.csv"
    assert main([str(tmp_path / "tree_007_b003.pcd"), str(tmp_path / "tree_007_b004.pcd"),
                 "--trunk", str(tmp_path / "trunk.pcd"), "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [r["tree_id"] for r in rows] == ["tree_007", "tree_007"] and [r["branch_id"] for r in rows] == ["3", "4"]
    assert abs(float(rows[0]["crotch_angle_deg"]) - 60.0) < 1.0 and rows[0]["notes"] == ""
    assert rows[1]["diameter_mm"] == "" and "only 3 points" in rows[1]["notes"]
    assert not any(p.name.startswith("traits.csv.tmp") for p in tmp_path.iterdir())
    assert main([str(tmp_path / "tree_007_b003.pcd"), "--ids", "a:9", "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert (rows[0]["tree_id"], rows[0]["branch_id"]) == ("a", "9") and "no trunk" in rows[0]["notes"]


def test_cli_scan_first_takes_from_the_completion_only_what_the_scan_cannot_measure(tmp_path, capsys):
    sc = scene(angle_deg=60.0)
    write_pcd(tmp_path / "trunk.pcd", sc["trunk"])
    write_pcd(tmp_path / "tree_007_b003.pcd", sc["cloud"])  # a scan that measures everything
    write_pcd(tmp_path / "tree_007_b004.pcd", sc["cloud"][:3])  # a scan that measures nothing
    write_pcd(tmp_path / "b004_completed.pcd", sc["cloud"])
    # One completion per scan: even one that reads another angle leaves the scan's (a mean helps only over mirrors).
    write_pcd(tmp_path / "b003_completed.pcd", scene(angle_deg=40.0)["cloud"])
    out = tmp_path / "traits.csv"
    scans = [str(tmp_path / "tree_007_b003.pcd"), str(tmp_path / "tree_007_b004.pcd")]
    completions = [str(tmp_path / "b003_completed.pcd"), str(tmp_path / "b004_completed.pcd")]
    assert main([*scans, "--trunk", str(tmp_path / "trunk.pcd"), "--out", str(out), "--completed", *completions]) == 0
    full, filled = list(csv.DictReader(out.open()))
    assert (full["branch_id"], filled["branch_id"]) == ("3", "4")  # ids from the scans, not the completions
    alone = measure_branch(sc["cloud"], trunk_points_m=sc["trunk"]).row()
    for name in TRAITS:
        assert float(full[name]) == pytest.approx(alone[name], abs=1e-3)
        assert float(filled[name]) == pytest.approx(alone[name], abs=1e-3)
    assert full["notes"] == ""
    for name in TRAITS:
        assert f"{name}: from completion (scan: only 3 points" in filled["notes"]
    # A completion that cannot be read leaves the scan's gaps, and says why.
    assert main([scans[1], "--completed", str(tmp_path / "missing.pcd"), "--out", str(out)]) == 0
    (row,) = list(csv.DictReader(out.open()))
    assert row["diameter_mm"] == "" and "only 3 points" in row["notes"] and "completion: unreadable" in row["notes"]
    assert main([*scans, "--completed", completions[0], "--out", str(out)]) == 1
    assert "--completed names 1 clouds but 2 scans" in capsys.readouterr().err


def test_fill_unmeasured_trusts_the_primary_and_fills_only_its_gaps():
    from real2sim.traits import BranchTraits, fill_unmeasured

    line = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    scan = BranchTraits(diameter_mm=None, crotch_angle_deg=55.0, length_cm=None, height_cm=120.0,
                        reasons={"diameter_mm": "arc too short", "length_cm": "no tip"}, method={"ghosts": "none"},
                        polyline_m=line)
    completion = BranchTraits(diameter_mm=14.0, crotch_angle_deg=70.0, length_cm=None, height_cm=121.0,
                              reasons={"length_cm": "too sparse"}, polyline_m=line * 2)
    merged = fill_unmeasured(scan, completion)
    # Measured by the scan: kept, whatever the completion says.
    assert merged.crotch_angle_deg == 55.0 and merged.height_cm == 120.0
    # Unmeasured by the scan: the completion's value, and the method says where it came from and why.
    assert merged.diameter_mm == 14.0 and merged.method["diameter_mm"] == "from completion (scan: arc too short)"
    assert merged.filled_from == {"diameter_mm": "completion"}
    assert merged.row()["notes"] == "length_cm: scan: no tip; completion: too sparse; " \
                                    "diameter_mm: from completion (scan: arc too short)"
    assert merged.polyline_m is completion.polyline_m  # geometry follows the diameter's source
    # Measured by neither: still None, with both reasons, never a silent gap.
    assert merged.length_cm is None
    assert merged.reasons == {"length_cm": "scan: no tip; completion: too sparse"}
    assert merged.method["ghosts"] == "none" and scan.diameter_mm is None  # inputs untouched
    both = fill_unmeasured(completion, scan)
    assert both.diameter_mm == 14.0 and both.polyline_m is completion.polyline_m



def test_scan_diameter_if_thick_takes_the_scans_diameter_only_where_the_completion_reads_thick():
    from real2sim.traits import BranchTraits, scan_diameter_if_thick

    line = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    scan = BranchTraits(diameter_mm=27.0, crotch_angle_deg=50.0, length_cm=40.0, height_cm=90.0,
                        polyline_m=line, radii_m=np.array([0.0135, 0.013]), diameter_arc_m=0.03)
    thick = BranchTraits(diameter_mm=21.0, crotch_angle_deg=60.0, length_cm=42.0, height_cm=91.0,
                         reasons={}, method={"ghosts": "none"}, polyline_m=line * 2, radii_m=np.array([0.01, 0.01]),
                         diameter_arc_m=0.05)
    merged = scan_diameter_if_thick(thick, lambda: scan, 15.0)
    # Thick by the completion's own reading: the scan's diameter, with the geometry it was read on.
    assert merged.diameter_mm == 27.0 and merged.radii_m is scan.radii_m and merged.polyline_m is scan.polyline_m
    assert merged.diameter_arc_m == 0.03
    # Every other trait stays the completion's.
    assert (merged.crotch_angle_deg, merged.length_cm, merged.height_cm) == (60.0, 42.0, 91.0)
    assert merged.filled_from == {"diameter_mm": "scan"} and merged.method["ghosts"] == "none"
    assert merged.row()["notes"].startswith("diameter_mm: from scan (completion: 21.0 mm, at least 15 mm")
    assert thick.diameter_mm == 21.0 and thick.filled_from == {} and "diameter_mm" not in thick.method  # untouched

    def never():
        raise AssertionError("a thin branch's scan is not measured")

    thin = BranchTraits(diameter_mm=14.9, crotch_angle_deg=60.0)
    assert scan_diameter_if_thick(thin, never, 15.0) is thin
    assert scan_diameter_if_thick(BranchTraits(reasons={"diameter_mm": "too sparse"}), never, 15.0).diameter_mm is None
    assert scan_diameter_if_thick(thick, never, 0.0) is thick  # 0: never
    assert scan_diameter_if_thick(thick, lambda: BranchTraits(reasons={"diameter_mm": "arc"}), 15.0) is thick
    assert scan_diameter_if_thick(BranchTraits(diameter_mm=15.0), lambda: scan, 15.0).diameter_mm == 27.0


def _leaning_branch_off_a_tapered_trunk():
    """A vertical trunk (radius 60 mm at z 0 to 40 mm at z 2 m) and, from its axis at z 1 m, 60 skeleton centres
    rising at 45 degrees to 0.3 m out, radius 12 mm tapering to 4 mm, in shuffled order."""
    trunk_centres = np.column_stack([np.zeros(21), np.zeros(21), np.linspace(0.0, 2.0, 21)])
    trunk_radii = np.linspace(0.06, 0.04, 21)
    out = np.linspace(0.0, 0.3, 60)
    centres = np.column_stack([out * np.cos(0.4), out * np.sin(0.4), 1.0 + out])
    radii = np.linspace(0.012, 0.004, 60)
    order = np.random.default_rng(7).permutation(60)
    return centres[order], radii[order], trunk_centres, trunk_radii


def test_skeleton_diameter_mm_is_twice_the_median_radius_of_the_centres_in_the_window_beyond_the_trunk():
    from real2sim.traits import skeleton_diameter_mm, trunk_axis_from_centres

    centres, radii, trunk_centres, trunk_radii = _leaning_branch_off_a_tapered_trunk()
    trunk = trunk_axis_from_centres(trunk_centres, trunk_radii)
    # Brute force: the trunk is the z axis, so a centre's distance from it is its xy norm, and the
    # trunk's radius at a centre's height is linear in z.
    beyond = np.linalg.norm(centres[:, :2], axis=1) - np.interp(centres[:, 2], trunk_centres[:, 2], trunk_radii)
    for window in ((0.01, 0.11), (0.02, 0.07), (0.0, 0.5)):
        inside = (beyond >= window[0]) & (beyond <= window[1])
        assert 3 <= inside.sum() < 60 or window == (0.0, 0.5)
        expected = 2000.0 * np.median(radii[inside])
        assert skeleton_diameter_mm(centres, radii, trunk, window) == pytest.approx(expected, rel=1e-9)
    # The trunk's surface, not its axis, starts the window: the whole trunk radius (about 50 mm) is passed first.
    assert skeleton_diameter_mm(centres, radii, trunk, (0.01, 0.11)) < 2000.0 * np.median(radii[beyond <= 0.11])
    # Order does not matter, and a centre without a radius does not count.
    order = np.argsort(beyond)
    assert skeleton_diameter_mm(centres[order], radii[order], trunk, (0.01, 0.11)) == pytest.approx(
        skeleton_diameter_mm(centres, radii, trunk, (0.01, 0.11)))
    zeroed = np.where(beyond < 0.05, 0.0, radii)
    assert skeleton_diameter_mm(centres, zeroed, trunk, (0.01, 0.11)) == pytest.approx(
        2000.0 * np.median(radii[(beyond >= 0.05) & (beyond <= 0.11)]))
    # Nothing to read: no centre in the window, no trunk radii, no trunk.
    assert skeleton_diameter_mm(centres, radii, trunk, (1.0, 2.0)) is None
    assert skeleton_diameter_mm(centres, radii, trunk_axis_from_centres(trunk_centres), (0.01, 0.11)) is None
    assert skeleton_diameter_mm(centres, radii, None, (0.01, 0.11)) is None


def test_skeleton_diameter_mm_reads_the_narrowest_fitted_reach_of_the_window_where_the_model_says_which():
    from real2sim.traits import skeleton_diameter_mm, trunk_axis_from_centres

    centres, radii, trunk_centres, trunk_radii = _leaning_branch_off_a_tapered_trunk()
    trunk = trunk_axis_from_centres(trunk_centres, trunk_radii)
    beyond = np.linalg.norm(centres[:, :2], axis=1) - np.interp(centres[:, 2], trunk_centres[:, 2], trunk_radii)
    window = (0.01, 0.11)
    inside = np.flatnonzero((beyond >= window[0]) & (beyond <= window[1]))
    assert len(inside) >= 9
    # A window as the bundled model gives a thick limb's: most radii the head's estimates (0), a few the
    # trained reach's circles (1) and a wider reach's (2). Brute force: the median of reach 1's alone.
    reach = np.zeros(60, dtype=np.int64)
    reach[inside[:3]], reach[inside[3:5]] = 1, 2
    reach[beyond > window[1]] = 1  # fitted centres outside the window do not count
    assert skeleton_diameter_mm(centres, radii, trunk, window, reach) == pytest.approx(
        2000.0 * np.median(radii[inside[:3]]), rel=1e-9)
    # Without the trained reach in the window, the next narrowest; without any circle, all as before.
    reach[inside[:3]] = 3
    assert skeleton_diameter_mm(centres, radii, trunk, window, reach) == pytest.approx(
        2000.0 * np.median(radii[inside[3:5]]), rel=1e-9)
    head_only = np.where(np.isin(np.arange(60), inside), 0, 1)
    assert skeleton_diameter_mm(centres, radii, trunk, window, head_only) == pytest.approx(
        skeleton_diameter_mm(centres, radii, trunk, window), rel=1e-9)
    with pytest.raises(ValueError, match="60 skeleton centres but 59 radius reaches"):
        skeleton_diameter_mm(centres, radii, trunk, window, reach[:-1])


def test_a_skeleton_diameter_from_the_radius_heads_estimates_alone_is_said_so():
    from real2sim.traits import (measure_completion, skeleton_diameter_mm, skeleton_diameter_reading,
                                 trunk_axis_from_centres)

    centres, radii, trunk_centres, trunk_radii = _leaning_branch_off_a_tapered_trunk()
    trunk = trunk_axis_from_centres(trunk_centres, trunk_radii)
    beyond = np.linalg.norm(centres[:, :2], axis=1) - np.interp(centres[:, 2], trunk_centres[:, 2], trunk_radii)
    window = (0.01, 0.11)
    inside = (beyond >= window[0]) & (beyond <= window[1])
    head_in_window = np.where(inside, 0, 1)  # circles fitted beyond the window only
    one_circle = head_in_window.copy()
    one_circle[np.flatnonzero(inside)[0]] = 1
    def is_estimate(*args):
        diameter, estimate = skeleton_diameter_reading(*args)
        assert diameter == skeleton_diameter_mm(*args)  # the same diameter, read once
        return estimate

    assert is_estimate(centres, radii, trunk, window, head_in_window)
    assert not is_estimate(centres, radii, trunk, window, one_circle)
    assert not is_estimate(centres, radii, trunk, window, None)  # the model does not say
    assert not is_estimate(centres, radii, trunk, (1.0, 2.0), head_in_window)  # nothing there
    assert not is_estimate(centres, radii, None, window, head_in_window)

    # As the Blender extension and onnx_export.complete read a completion: its scan's cloud and four skeletons,
    # two of them with no circle in the window.
    branch = scene(n_branch=6000, n_trunk=12000)
    trunk = trunk_axis_from_centres(branch["trunk_axis"], branch["trunk_radii"])
    skeleton, skeleton_radii = branch["skeleton"], branch["skeleton_radii"]
    far = np.linalg.norm(skeleton[:, :2], axis=1) > 0.2  # fitted only beyond the window
    reaches = [np.ones(100, dtype=np.int64)] * 2 + [np.where(far, 1, 0)] * 2
    skeletons = [(skeleton, skeleton_radii, reach) for reach in reaches]
    read = measure_completion([branch["cloud"]], skeletons, window, trunk, junction_m=branch["junction"])
    expected = [skeleton_diameter_mm(skeleton, skeleton_radii, trunk, window, reach) for reach in reaches]
    assert read.diameter_mm == pytest.approx(np.median(expected))
    assert "median of 4 mirrored completions (2 of them with no scan circle there" in read.method["diameter_mm"]
    fitted = measure_completion([branch["cloud"]], skeletons[:2], window, trunk, junction_m=branch["junction"])
    assert "no scan circle" not in fitted.method["diameter_mm"]


def test_with_skeleton_diameter_takes_the_median_skeleton_diameter_over_the_scan_rule_and_scan_first():
    from real2sim.traits import BranchTraits, scan_diameter_if_thick, scan_first, with_skeleton_diameter

    line = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    cloud = BranchTraits(diameter_mm=11.0, crotch_angle_deg=60.0, length_cm=42.0, height_cm=91.0,
                         method={"ghosts": "none"}, polyline_m=line, radii_m=np.array([0.0055, 0.005]))
    read = with_skeleton_diameter(cloud, [24.0, None, 20.0, 30.0], "mirrored completions")
    assert read.diameter_mm == 24.0  # the median of the three that read one
    assert (read.crotch_angle_deg, read.length_cm, read.height_cm) == (60.0, 42.0, 91.0)
    assert read.polyline_m is cloud.polyline_m and read.method["ghosts"] == "none"  # the cloud's geometry and notes
    assert read.filled_from == {"diameter_mm": "skeleton"}
    assert read.row()["notes"].startswith("diameter_mm: 2 x the median skeleton radius")
    assert "median of 3 mirrored completions" in read.method["diameter_mm"]
    assert "no scan circle" not in read.method["diameter_mm"]
    estimated = with_skeleton_diameter(cloud, [24.0, None, 20.0, 30.0], "mirrored completions", estimates=1)
    assert estimated.diameter_mm == 24.0
    assert "median of 3 mirrored completions (1 of them with no scan circle there" in estimated.method["diameter_mm"]
    assert cloud.diameter_mm == 11.0 and cloud.filled_from == {}  # untouched
    assert with_skeleton_diameter(cloud, [None, None]) is cloud and with_skeleton_diameter(cloud, []) is cloud
    unread = BranchTraits(reasons={"diameter_mm": "too sparse", "length_cm": "no tip"})
    filled = with_skeleton_diameter(unread, [18.0])
    assert filled.diameter_mm == 18.0 and filled.reasons == {"length_cm": "no tip"}

    def never():
        raise AssertionError("a skeleton's diameter does not ask the scan")

    # A thick skeleton diameter keeps its reading: the scan rule mends the cloud's thin reading only.
    assert scan_diameter_if_thick(read, never, 15.0) is read
    # Scan first takes it over the scan's own diameter, and the rest from the scan (the completion only for gaps;
    # the angle the scan's alone at weight 0, the next test blends it).
    scan = BranchTraits(diameter_mm=27.0, crotch_angle_deg=50.0, length_cm=40.0, height_cm=90.0, polyline_m=line * 3)
    first = scan_first(scan, lambda: read, 0.0)
    assert first.diameter_mm == 24.0 and first.filled_from == {"diameter_mm": "skeleton"}
    assert (first.crotch_angle_deg, first.length_cm, first.height_cm) == (50.0, 40.0, 90.0)
    assert first.polyline_m is scan.polyline_m and scan.diameter_mm == 27.0
    assert first.row()["notes"].startswith("diameter_mm: from completion: 2 x the median skeleton radius")
    gappy = BranchTraits(diameter_mm=None, crotch_angle_deg=50.0, reasons={"diameter_mm": "arc too short",
                                                                           "length_cm": "no tip", "height_cm": "no"})
    filled = scan_first(gappy, lambda: read, 0.0)
    assert (filled.diameter_mm, filled.crotch_angle_deg, filled.length_cm) == (24.0, 50.0, 42.0)
    assert filled.filled_from == {"diameter_mm": "skeleton", "length_cm": "completion", "height_cm": "completion"}
    assert "diameter_mm" not in filled.reasons
    assert scan_first(scan, lambda: cloud, 0.0) is scan  # a cloud's diameter: the scan's stands


def test_a_diameter_withheld_leaves_the_other_traits_and_scan_first_takes_the_scans():
    from real2sim.traits import BranchTraits, scan_first, with_skeleton_diameter, without_diameter

    line = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    cloud = BranchTraits(diameter_mm=11.0, crotch_angle_deg=60.0, length_cm=42.0, height_cm=91.0, polyline_m=line,
                         diameter_arc_m=0.05, method={"ghosts": "none"})
    completion = with_skeleton_diameter(cloud, [9.0, 10.0], "mirrored completions")
    withheld = without_diameter(completion, "the scan's points lie 9.6 mm apart")
    assert withheld.diameter_mm is None and withheld.diameter_arc_m is None
    assert withheld.reasons == {"diameter_mm": "the scan's points lie 9.6 mm apart"}
    assert withheld.filled_from == {} and withheld.method == {"ghosts": "none"}
    assert (withheld.crotch_angle_deg, withheld.length_cm, withheld.height_cm) == (60.0, 42.0, 91.0)
    assert withheld.polyline_m is line and completion.diameter_mm == 9.5  # untouched
    # Scan first: a scan that reads a diameter keeps it (the skeleton's would have replaced it) ...
    scan = BranchTraits(diameter_mm=27.0, crotch_angle_deg=50.0, length_cm=40.0, height_cm=90.0)
    assert scan_first(scan, lambda: completion, 0.0).diameter_mm == 9.5
    assert scan_first(scan, lambda: withheld, 0.0).diameter_mm == 27.0
    # ... and one that reads none has none, with both reasons.
    unread = BranchTraits(crotch_angle_deg=50.0, length_cm=40.0, height_cm=90.0,
                          reasons={"diameter_mm": "only 17 dense points"})
    first = scan_first(unread, lambda: withheld, 0.0)
    assert first.diameter_mm is None
    assert first.reasons["diameter_mm"] == "scan: only 17 dense points; completion: the scan's points lie 9.6 mm apart"


def test_scan_first_reads_the_crotch_angle_as_the_weighted_mean_of_scan_and_completion_where_both_read_one():
    from real2sim.traits import SCAN_FIRST_ANGLE_WEIGHT, BranchTraits, blended_angle, scan_first

    scan = BranchTraits(diameter_mm=12.0, crotch_angle_deg=50.0, length_cm=40.0, height_cm=90.0)
    completion = BranchTraits(diameter_mm=10.0, crotch_angle_deg=62.0, length_cm=45.0, height_cm=91.0)
    mean = scan_first(scan, lambda: completion, SCAN_FIRST_ANGLE_WEIGHT)
    assert mean.crotch_angle_deg == pytest.approx((1 - SCAN_FIRST_ANGLE_WEIGHT) * 50.0 + SCAN_FIRST_ANGLE_WEIGHT * 62.0)
    assert (mean.diameter_mm, mean.length_cm, mean.height_cm) == (12.0, 40.0, 90.0)  # the rest stays the scan's
    assert mean.filled_from == {"crotch_angle_deg": "scan and completion"}
    assert "scan (50.0 deg)" in mean.row()["notes"] and "completion (62.0 deg)" in mean.row()["notes"]
    assert scan_first(scan, lambda: completion, 0.25).crotch_angle_deg == pytest.approx(53.0)
    assert scan_first(scan, lambda: completion, 1.0).crotch_angle_deg == pytest.approx(62.0)
    assert scan.crotch_angle_deg == 50.0 and scan.filled_from == {}  # untouched
    # One reading alone: the scan's angle, or the completion's for a scan that reads none.
    no_angle = BranchTraits(crotch_angle_deg=None, reasons={"crotch_angle_deg": "no trunk given"})
    assert scan_first(scan, lambda: no_angle, SCAN_FIRST_ANGLE_WEIGHT).crotch_angle_deg == 50.0
    gap = BranchTraits(diameter_mm=12.0, crotch_angle_deg=None, length_cm=40.0, height_cm=90.0,
                       reasons={"crotch_angle_deg": "branch too short for a direction"})
    filled = scan_first(gap, lambda: completion, SCAN_FIRST_ANGLE_WEIGHT)
    assert filled.crotch_angle_deg == 62.0 and filled.filled_from == {"crotch_angle_deg": "completion"}
    with pytest.raises(ValueError, match="0 to 1, got 1.5"):
        blended_angle(scan, scan, completion, 1.5)


def test_median_traits_takes_each_trait_from_the_readings_that_measure_it():
    from real2sim.traits import BranchTraits, median_traits

    line = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    readings = [
        BranchTraits(diameter_mm=10.0, crotch_angle_deg=40.0, length_cm=None, height_cm=100.0,
                     reasons={"length_cm": "no tip"}, polyline_m=line),
        BranchTraits(diameter_mm=30.0, crotch_angle_deg=90.0, length_cm=None, height_cm=101.0,
                     reasons={"length_cm": "too sparse"}, polyline_m=line * 2),
        BranchTraits(diameter_mm=13.0, crotch_angle_deg=44.0, length_cm=None, height_cm=102.0,
                     reasons={"length_cm": "no tip"}, polyline_m=line * 3, method={"ghosts": "none"}),
        BranchTraits(diameter_mm=None, crotch_angle_deg=47.0, length_cm=None, height_cm=None,
                     reasons={"diameter_mm": "arc too short", "length_cm": "no tip", "height_cm": "no trunk"}),
    ]
    merged = median_traits(readings, "mirrored completions")
    # One wild reading of three (30 mm, 90 deg) moves the median to its neighbour, not toward itself.
    assert merged.diameter_mm == 13.0 and merged.crotch_angle_deg == pytest.approx(45.5)
    assert merged.height_cm == 101.0  # the median of the three that measure it
    assert merged.method["diameter_mm"] == "median of 3 of 4 mirrored completions"
    assert merged.method["crotch_angle_deg"] == "median of 4 of 4 mirrored completions"
    # The geometry is the reading whose diameter is the reported one, with its processing notes.
    assert merged.polyline_m is readings[2].polyline_m and merged.method["ghosts"] == "none"
    # Measured by none: None, with every distinct reason.
    assert merged.length_cm is None
    assert merged.reasons == {"length_cm": "none of the 4 mirrored completions measures it: no tip; too sparse"}
    assert readings[3].diameter_mm is None and "diameter_mm" not in readings[0].method  # inputs untouched
    one = median_traits(readings[:1])
    assert (one.diameter_mm, one.crotch_angle_deg, one.height_cm) == (10.0, 40.0, 100.0)
    with pytest.raises(ValueError, match="at least one"):
        median_traits([])


def test_measure_readings_is_the_median_of_measure_branch_over_the_clouds():
    from real2sim.traits import measure_readings, median_traits

    sc = scene(angle_deg=60.0)
    inputs = dict(trunk_axis_m=sc["trunk_axis"], trunk_radii_m=sc["trunk_radii"])
    rng = np.random.default_rng(3)
    clouds = [sc["cloud"], sc["cloud"] * [1.1, 1.1, 1.0], sc["cloud"] + rng.normal(0, 0.0005, sc["cloud"].shape)]
    each = [measure_branch(c, **inputs) for c in clouds]
    merged = measure_readings(clouds, "clouds", **inputs)
    assert merged.row() == median_traits(each, "clouds").row()
    assert merged.diameter_mm == pytest.approx(np.median([t.diameter_mm for t in each]))
    assert len({round(t.diameter_mm, 3) for t in each}) == 3  # three different readings went into it
    assert measure_readings(clouds[:1], **inputs).row() == each[0].row()  # one cloud: its own traits
