"""Branch completion with an exported ONNX model: numpy + onnxruntime + real2sim only (never torch).

This is the runtime Blender uses (DESIGN 2 and 3: it imports in Blender's Python, where only
bpy, numpy and the bundled wheels exist). One cloud in metres goes in, in any frame:

    completer = BranchCompleter("model.onnx", threads=2)
    result = completer.complete(points_m)           # (N, 3) metres
    result.dense, result.coarse, result.skeleton, result.skeleton_radii   # metres, the input's frame

What happens to a cloud (the same rules as training, DESIGN 4.3):

1. refused when it holds NaN or inf, or fewer than :data:`MIN_POINTS` points (``InvalidPointsError``);
2. resampled to the model's input count with :func:`real2sim.sampling.resample_indices`, the rule of
   ``training.data``: a random subset, or every point once plus random repeats, drawn from
   ``numpy.random.default_rng(seed)`` (``seed`` = 0 unless given), so a cloud always gives the same
   result, alone or inside :meth:`BranchCompleter.complete_many`;
3. normalised with :func:`real2sim.normalization.normalization_from_partial` of the resampled cloud
   (the partial alone), run, and the outputs inverted to metres (radii scaled only). Outputs are
   float64, since an input frame may lie far from the origin (georeferenced scans).
4. for a format 3 model whose skeleton radii are the scan's circles, the cloud itself (at most
   :data:`MAX_SCAN_POINTS`, a seeded random subset of more), normalised the same way, is its second input
   :data:`SCAN_INPUT_NAME`: the circles are fitted to every point, not to the resample.

``mirror`` = (sx, sy) completes the cloud mirrored in x and / or y (signs of :data:`MIRRORS`, the
group training's augmentation draws from; z, up, is never flipped) and mirrors the outputs back.
The model is not mirror-symmetric, so the four mirrors give four different completions of one
scan; :meth:`BranchCompleter.complete_mirrored` returns all four, and the median of their traits
(``real2sim.traits.median_traits``) is how the Sim2Real report and the Blender extension read a
completion (:class:`CompletionReading`), with the scan's own diameter for a branch the completion reads thick.

On load the model is checked against what this runtime understands (:class:`ModelCompatibilityError`
says why not): the metadata written by ``onnx_export.export`` is present, its format version is one
of :data:`SUPPORTED_FORMAT_VERSIONS`, its normalisation is this library's, and the recorded point
counts match the graph's input and output shapes.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from real2sim.normalization import NORMALIZATION_METHOD, Normalization, normalization_from_partial
from real2sim.sampling import MAX_SCAN_POINTS, padded_scans, resample_indices, scan_subset_indices
from real2sim.traits import SCAN_FIRST_ANGLE_WEIGHT, BranchTraits, without_diameter

__all__ = [
    "BranchCompleter", "BranchCompletion", "InvalidPointsError", "ModelCompatibilityError", "FORMAT_VERSION",
    "SUPPORTED_FORMAT_VERSIONS", "MIN_POINTS", "INPUT_NAME", "SCAN_INPUT_NAME", "MAX_SCAN_POINTS", "OUTPUT_NAMES",
    "RADIUS_REACH_OUTPUT", "META",
    "REQUIRED_METADATA", "MIRRORS", "CompletionReading", "default_model_path",
]

# Of the exported graph's interface and metadata; bump when either changes. 2: a model whose skeleton radii are
# the scan's circles also outputs RADIUS_REACH_OUTPUT; 3: such a model also takes SCAN_INPUT_NAME. Version 1 and
# 2 models read as before, without them.
FORMAT_VERSION = 3
SUPPORTED_FORMAT_VERSIONS = frozenset({1, 2, 3})
MIN_POINTS = 16  # fewer points say nothing about a branch's shape; also the smallest kNN k in the models
INPUT_NAME = "partial"
# (batch, scan_points, 3) float32, normalised as INPUT_NAME, of a format 3 model whose radii are the scan's
# circles: the cloud they are fitted to. The scan itself, not its resample to input_points, so that each circle
# holds several times the points (session 48: the bundled model's trained reach fitted a circle at 66-77 % of
# the diameter window's centres, against 54-66 % on the resample). At most MAX_SCAN_POINTS of it, padded in a
# batch with SCAN_PADDING (both real2sim.sampling's, shared with training's circles_on_scan).
SCAN_INPUT_NAME = "scan"
OUTPUT_NAMES = ("coarse", "dense", "skeleton", "skeleton_radii")  # the last two only with the skeleton branch
# (batch, skeleton_points) int64, after OUTPUT_NAMES, from a model whose radii are the scan's circles (format 2):
# which reach's circle gave each radius (1 the trained reach, 2... wider ones), 0 where it is the radius head's.
RADIUS_REACH_OUTPUT = "skeleton_radius_reach"
DEFAULT_BATCH = 16
# (x sign, y sign): the identity first. The bounding-box centre and radius of the normalisation
# mirror with the cloud, so a flip of the normalised input is a flip of the metres.
MIRRORS = ((1, 1), (-1, 1), (1, -1), (-1, -1))

# metadata_props keys (written by onnx_export.export, read here: one definition of both sides)
META = {
    "format_version": "real2sim.format_version",
    "model_version": "real2sim.model_version",
    "normalization": "real2sim.normalization",
    "input_points": "real2sim.input_points",
    "coarse_points": "real2sim.coarse_points",
    "dense_points": "real2sim.dense_points",
    "skeleton_points": "real2sim.skeleton_points",  # "0" without the skeleton branch
    "outputs": "real2sim.outputs",  # JSON list of output names
    "variant": "real2sim.variant",
    "training_config": "real2sim.training_config",  # JSON of TrainingConfig.to_dict()
    "training_data_sha256": "real2sim.training_data_sha256",  # sha256 of the dataset's manifest.json, or "unknown"
    "checkpoint": "real2sim.checkpoint",  # JSON: file name, sha256, stage, epoch
}
REQUIRED_METADATA = ("format_version", "model_version", "normalization", "input_points", "coarse_points",
                     "dense_points", "skeleton_points", "outputs", "variant", "training_config",
                     "training_data_sha256")


def default_model_path() -> Path:
    """The path of the model shipped as package data (onnx_export/models/branch_completion.onnx); it may be absent."""
    return Path(__file__).parent / "models" / "branch_completion.onnx"


class ModelCompatibilityError(ValueError):
    """An ONNX file this runtime cannot use; the message names the file and the reason."""


class InvalidPointsError(ValueError):
    """An input cloud that cannot be completed (wrong shape, NaN/inf, too few points)."""


@dataclass(frozen=True)
class BranchCompletion:
    """One completed branch, in metres and in the frame of the input cloud (float64 arrays).

    dense (dense_points, 3), coarse (coarse_points, 3); skeleton (skeleton_points, 3) and
    skeleton_radii (skeleton_points,) metres, or None for a model without the skeleton branch;
    normalization: the partial's :class:`~real2sim.normalization.Normalization` that was applied;
    skeleton_radius_reach (skeleton_points,) int64, which reach's scan circle gave each radius (0: the
    radius head's), or None for a model that does not say (RADIUS_REACH_OUTPUT).
    """

    dense: np.ndarray
    coarse: np.ndarray
    skeleton: np.ndarray | None
    skeleton_radii: np.ndarray | None
    normalization: Normalization
    skeleton_radius_reach: np.ndarray | None = None


@dataclass(frozen=True)
class CompletionReading:
    """How a completed branch is measured: the median of the traits of its first ``mirrors`` of MIRRORS (1: alone);
    the diameter from the model's skeleton (``diameter_from_skeleton``), else its scan's where that median reads
    at least ``scan_diameter_from_mm``; scan first, the crotch angle weighted ``scan_first_angle_weight`` to the
    completion's; no diameter from the completion of a scan sparser than ``max_scan_spacing_mm``."""

    # 4 read best of 1-4 on validation at both seeds measured: 0.86x and 0.94x the scan's diameter error
    # where it measures, against 1.07x and 1.33x for the unmirrored completion (docs/training.md, session 18).
    mirrors: int = 4
    # Where the completed cloud reads a diameter of at least this (mm), the branch's scan gives the diameter
    # (real2sim.traits.scan_diameter_if_thick; not where the skeleton gives it); 0: never. 15 read closest
    # on validation of 15, 20 and 25, for run 49 (0.80x the scan's error, against 1.01x for the completion
    # alone), and also closer on the unseen trees and test; at a second seed 0.84x (0.90x alone)
    # (docs/training.md, session 40).
    scan_diameter_from_mm: float = 15.0
    # The diameter: 2 x the median radius of the model's skeleton centres that lie skeleton_diameter_window_m
    # beyond the trunk's surface (real2sim.traits.skeleton_diameter_mm; of those, the narrowest scan-circle
    # reach's where the model says which, session 47), the median over the mirrors, for a
    # model whose radii are the scan's circles (BranchCompleter.skeleton_radii_from_scan; a radius head's read
    # 3-5 mm off, session 17); the completed cloud's where the model has no such skeleton, the trunk is not
    # known or no centre lies there. It read 0.52x, 0.66x and 0.66x the scan's error on validation at three
    # seeds (0.80x and 0.84x for the scan's diameter from 15 mm at the first two), and closer than the scan on
    # the unseen trees and test too; the window was chosen on validation (docs/training.md, session 41).
    diameter_from_skeleton: bool = True
    skeleton_diameter_window_m: tuple[float, float] = (0.01, 0.11)
    # Scan first: where the scan and the median of all the mirrors' completions both read a crotch angle, the
    # completion's weight in their mean (real2sim.traits.blended_angle; scan_first_angle_weight_for); 0: the scan's.
    scan_first_angle_weight: float = SCAN_FIRST_ANGLE_WEIGHT
    # A completion of a scan whose points lie farther apart than this (mm, the median distance to the nearest
    # other point, real2sim.cloud_units.median_point_spacing_m) gives no diameter; 0: always one. The bundled
    # model was trained on scans 1.3-1.9 mm apart; on fb36's test views thinned by voxels it read diameters
    # 1.39-1.45 mm off under 2.5 mm apart, 2.3-2.4 mm off at 2.5-3.25, and 3.2-6.0 mm off, 2.1-5.6 mm thin,
    # beyond (docs/onnx.md, "Sparse scans").
    max_scan_spacing_mm: float = 3.0

    def sparse_scan_reason(self, scan_spacing_mm: float) -> str | None:
        """Why the completion of a scan whose points lie scan_spacing_mm apart (median_point_spacing_m, in mm) gives
        no diameter, or None (NaN, a scan of under 2 points: None)."""
        if self.max_scan_spacing_mm == 0 or not scan_spacing_mm > self.max_scan_spacing_mm:
            return None
        return (f"the scan's points lie {scan_spacing_mm:.1f} mm apart (median), farther than the "
                f"{self.max_scan_spacing_mm:g} mm up to which the model's diameters hold: a completion of it "
                f"reads branches thin")

    def without_diameter_if_sparse(self, completion: BranchTraits, scan_spacing_mm: float) -> BranchTraits:
        """A completion's traits, without their diameter (real2sim.traits.without_diameter) where its scan's points
        lie more than max_scan_spacing_mm apart (sparse_scan_reason); inputs are not changed."""
        reason = self.sparse_scan_reason(scan_spacing_mm)
        return completion if reason is None else without_diameter(completion, reason)

    def scan_first_angle_weight_for(self, completions: int) -> float:
        """The completion's weight in a scan-first crotch angle read from this many mirrored completions of a scan:
        scan_first_angle_weight for the median of all of MIRRORS, 0 (the scan's angle) for fewer, since one
        completion's angle meaned with the scan's reads worse than the scan's (docs/training.md, session 45)."""
        return self.scan_first_angle_weight if completions >= len(MIRRORS) else 0.0

    def __post_init__(self) -> None:
        if not 1 <= int(self.mirrors) <= len(MIRRORS):
            raise ValueError(f"mirrors must be 1 to {len(MIRRORS)}, got {self.mirrors}")
        if not self.scan_diameter_from_mm >= 0:
            raise ValueError(f"scan_diameter_from_mm must be 0 (never) or more, got {self.scan_diameter_from_mm}")
        if not 0 <= self.scan_first_angle_weight <= 1:
            raise ValueError(f"scan_first_angle_weight must be 0 to 1, got {self.scan_first_angle_weight}")
        if not self.max_scan_spacing_mm >= 0:
            raise ValueError(f"max_scan_spacing_mm must be 0 (never) or more, got {self.max_scan_spacing_mm}")
        window = tuple(self.skeleton_diameter_window_m)
        if len(window) != 2 or not 0 <= window[0] < window[1]:
            raise ValueError(f"skeleton_diameter_window_m must be two distances (m) from 0 up, the first the nearer, "
                             f"got {self.skeleton_diameter_window_m!r}")
        object.__setattr__(self, "skeleton_diameter_window_m", (float(window[0]), float(window[1])))


def _require(condition: bool, path, reason: str) -> None:
    if not condition:
        raise ModelCompatibilityError(f"{path}: {reason}")


def _int_metadata(values: dict, key: str, path) -> int:
    text = values[META[key]]
    try:
        return int(text)
    except ValueError:
        raise ModelCompatibilityError(f"{path}: metadata {META[key]} = {text!r} is not an integer") from None


class BranchCompleter:
    """An exported branch completion model, checked on load, that completes clouds in metres.

    model_path: the .onnx file of ``python -m onnx_export.export``. threads: onnxruntime's
    intra-op thread count (None: onnxruntime's default, all cores). providers: onnxruntime
    execution providers (default CPU only, the same numbers everywhere).
    """

    def __init__(self, model_path: str | os.PathLike, threads: int | None = None,
                 providers: Sequence[str] | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(model_path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such ONNX model")
        if threads is not None and int(threads) < 1:
            raise ValueError(f"threads must be >= 1 or None, got {threads}")
        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        options.log_severity_level = 3  # errors only
        try:
            self.session = ort.InferenceSession(str(self.path), options,
                                                providers=list(providers or ["CPUExecutionProvider"]))
        except Exception as error:  # onnxruntime raises several private types for unreadable models
            raise ModelCompatibilityError(f"{self.path}: onnxruntime cannot load it ({error})") from None
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self._check()

    # ------------------------------------------------------------------ model check

    def _check(self) -> None:
        path, values = self.path, self.metadata
        missing = [META[k] for k in REQUIRED_METADATA if META[k] not in values]
        _require(not missing, path, f"not a model of onnx_export.export: metadata missing {', '.join(missing)}")
        version = _int_metadata(values, "format_version", path)
        _require(version in SUPPORTED_FORMAT_VERSIONS, path,
                 f"format version {version} is not supported by this runtime (supported: "
                 f"{', '.join(map(str, sorted(SUPPORTED_FORMAT_VERSIONS)))}); re-export the checkpoint with this "
                 f"version of onnx_export")
        method = values[META["normalization"]]
        _require(method == NORMALIZATION_METHOD, path,
                 f"normalisation {method!r} is not this library's {NORMALIZATION_METHOD!r}")
        try:
            outputs = json.loads(values[META["outputs"]])
            self.training_config = json.loads(values[META["training_config"]])
        except ValueError as error:
            raise ModelCompatibilityError(f"{path}: metadata is not valid JSON ({error})") from None
        self.input_points = _int_metadata(values, "input_points", path)
        self.coarse_points = _int_metadata(values, "coarse_points", path)
        self.dense_points = _int_metadata(values, "dense_points", path)
        self.skeleton_points = _int_metadata(values, "skeleton_points", path)
        self.variant = values[META["variant"]]
        self.model_version = values[META["model_version"]]
        self.format_version = version
        self.training_data_sha256 = values[META["training_data_sha256"]]
        self.has_skeleton = "skeleton" in outputs
        # The model moves its skeleton centres onto circles fitted to the input cloud and takes their radii
        # (training.model.ModelConfig.skeleton_scan_circle): radii that read a diameter (CompletionReading).
        self.skeleton_radii_from_scan = self.has_skeleton and bool(
            self.training_config.get("model", {}).get("skeleton_scan_circle", False))
        self.has_radius_reach = RADIUS_REACH_OUTPUT in outputs
        _require(self.has_radius_reach == (self.skeleton_radii_from_scan and version >= 2), path,
                 f"format version {version} model {'with' if self.skeleton_radii_from_scan else 'without'} scan "
                 f"circles, but its outputs {outputs} {'name' if self.has_radius_reach else 'lack'} "
                 f"{RADIUS_REACH_OUTPUT!r}")

        inputs = self.session.get_inputs()
        # The model fits its circles to the scan it is given (format 3), not to the resampled partial.
        self.takes_scan = self.skeleton_radii_from_scan and version >= 3
        expected_inputs = [INPUT_NAME, SCAN_INPUT_NAME] if self.takes_scan else [INPUT_NAME]
        _require([i.name for i in inputs] == expected_inputs, path,
                 f"graph inputs {[i.name for i in inputs]}, expected {expected_inputs}")
        if self.takes_scan:
            scan_shape = inputs[1].shape
            _require(len(scan_shape) == 3 and scan_shape[2] == 3 and not isinstance(scan_shape[1], int), path,
                     f"scan input shape {scan_shape} is not (batch, any number of points, 3)")
        shape = inputs[0].shape
        _require(len(shape) == 3 and shape[2] == 3, path, f"input shape {shape} is not (batch, points, 3)")
        _require(shape[1] == self.input_points, path,
                 f"metadata says {self.input_points} input points but the graph's input shape is {shape}")
        _require(not isinstance(shape[0], int) or shape[0] < 0, path,
                 f"the graph's batch dimension is fixed ({shape[0]}); export with a dynamic batch")
        expected = [*(OUTPUT_NAMES if self.has_skeleton else OUTPUT_NAMES[:2]),
                    *([RADIUS_REACH_OUTPUT] if self.has_radius_reach else [])]
        graph_outputs = {o.name: o.shape for o in self.session.get_outputs()}
        _require(outputs == expected and set(expected) <= set(graph_outputs), path,
                 f"outputs {sorted(graph_outputs)} (metadata {outputs}) are not {expected}")
        counts = {"coarse": (self.coarse_points, 3), "dense": (self.dense_points, 3)}
        if self.has_skeleton:
            counts.update(skeleton=(self.skeleton_points, 3), skeleton_radii=(self.skeleton_points,))
        if self.has_radius_reach:
            counts[RADIUS_REACH_OUTPUT] = (self.skeleton_points,)
        for name, tail in counts.items():
            got = tuple(graph_outputs[name][1:])
            _require(got == tail,
                     path, f"output {name} has shape {graph_outputs[name]}, metadata says (batch, "
                           f"{', '.join(map(str, tail))})")

    # ------------------------------------------------------------------ inference

    def prepare(self, points_m, seed: int = 0) -> tuple[np.ndarray, Normalization]:
        """The model input of one cloud: normalised (input_points, 3) float32, and its normalisation."""
        a = np.asarray(points_m)
        if a.ndim != 2 or a.shape[1] != 3:
            raise InvalidPointsError(f"a cloud must have shape (N, 3), got {a.shape}")
        if a.dtype.kind not in "fiu":
            raise InvalidPointsError(f"a cloud must hold numbers, got dtype {a.dtype}")
        a = a.astype(np.float64, copy=False)
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise InvalidPointsError(f"the cloud has {int(bad.sum())} of {len(a)} points with NaN or inf "
                                     f"coordinates; remove them first")
        if len(a) < MIN_POINTS:
            raise InvalidPointsError(f"the cloud has {len(a)} points; at least {MIN_POINTS} are needed")
        rng = np.random.default_rng(seed)
        resampled = a[resample_indices(len(a), self.input_points, rng)]
        norm = normalization_from_partial(resampled)
        return norm.apply(resampled).astype(np.float32), norm

    def prepare_scan(self, points_m, normalization: Normalization, seed: int = 0) -> np.ndarray:
        """A checked cloud (N, 3) metres -> its scan input, normalised (S, 3) float32: every point, or a random
        MAX_SCAN_POINTS of more (drawn from ``numpy.random.default_rng(seed)``)."""
        a = np.asarray(points_m, dtype=np.float64)
        a = a[scan_subset_indices(len(a), np.random.default_rng(seed), MAX_SCAN_POINTS)]
        return normalization.apply(a).astype(np.float32)

    def run_normalised(self, partial: np.ndarray, scan: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The raw graph: normalised (B, input_points, 3) float32 -> {output name: (B, ...)}, float32 but the reach.

        scan (B, S, 3) normalised, for a model that takes one (takes_scan; padded with SCAN_PADDING where a cloud
        has fewer): what its circles are fitted to; None: the partial itself, as in training.
        """
        partial = np.ascontiguousarray(partial, dtype=np.float32)
        if partial.ndim != 3 or partial.shape[1:] != (self.input_points, 3):
            raise InvalidPointsError(f"normalised input must be (B, {self.input_points}, 3), got {partial.shape}")
        feed = {INPUT_NAME: partial}
        if self.takes_scan:
            scan = partial if scan is None else np.ascontiguousarray(scan, dtype=np.float32)
            if scan.ndim != 3 or scan.shape[0] != partial.shape[0] or scan.shape[2] != 3 or scan.shape[1] < 1:
                raise InvalidPointsError(f"normalised scan must be ({partial.shape[0]}, S >= 1, 3), got {scan.shape}")
            feed[SCAN_INPUT_NAME] = scan
        elif scan is not None:
            raise ValueError(f"{self.path}: this model takes no scan input (format {self.format_version})")
        names = [o.name for o in self.session.get_outputs() if o.name in (*OUTPUT_NAMES, RADIUS_REACH_OUTPUT)]
        return dict(zip(names, self.session.run(names, feed)))

    def complete(self, points_m, seed: int = 0, mirror: tuple[int, int] = MIRRORS[0]) -> BranchCompletion:
        """Complete one partial branch (N, 3) in metres; outputs in metres in the same frame."""
        return self.complete_many([points_m], seed=seed, mirror=mirror)[0]

    def complete_mirrored(self, points_m, seed: int = 0, mirrors: int = len(MIRRORS)) -> list[BranchCompletion]:
        """The completions of one partial branch (N, 3) metres under the first ``mirrors`` of :data:`MIRRORS`."""
        CompletionReading(mirrors)  # the one check of the count
        return [self.complete(points_m, seed=seed, mirror=mirror) for mirror in MIRRORS[:mirrors]]

    def complete_many(self, clouds: Sequence, seed: int = 0, batch_size: int = DEFAULT_BATCH,
                      mirror: tuple[int, int] = MIRRORS[0]) -> list[BranchCompletion]:
        """Complete several clouds (each (N_i, 3) metres), batch_size of them per run; one result per cloud.

        Each cloud is resampled with the same seed and mirrored with the same mirror (one of
        :data:`MIRRORS`), so its result equals ``complete(cloud, seed, mirror)``.
        A bad cloud is refused before anything runs, its position in the list named.
        """
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if tuple(mirror) not in MIRRORS:
            raise ValueError(f"mirror must be one of {MIRRORS}, got {mirror!r}")
        signs = np.array([mirror[0], mirror[1], 1], dtype=np.float32)
        prepared = []
        for position, cloud in enumerate(clouds):
            try:
                prepared.append(self.prepare(cloud, seed))
            except InvalidPointsError as error:
                raise InvalidPointsError(f"cloud {position}: {error}") if len(clouds) > 1 else error from None
        results: list[BranchCompletion] = []
        for start in range(0, len(prepared), int(batch_size)):
            chunk = prepared[start:start + int(batch_size)]
            scans = None
            if self.takes_scan:
                scans = padded_scans([self.prepare_scan(cloud, norm, seed)
                                      for cloud, (_, norm) in zip(clouds[start:start + int(batch_size)], chunk)]) * signs
            outputs = self.run_normalised(np.stack([p for p, _ in chunk]) * signs, scans)
            for row, (_, norm) in enumerate(chunk):
                back = lambda name: norm.invert(outputs[name][row].astype(np.float64) * signs)  # noqa: E731
                results.append(BranchCompletion(
                    dense=back("dense"), coarse=back("coarse"),
                    skeleton=back("skeleton") if self.has_skeleton else None,
                    skeleton_radii=(norm.invert_radii(outputs["skeleton_radii"][row].astype(np.float64))
                                    if self.has_skeleton else None),
                    normalization=norm,
                    skeleton_radius_reach=(outputs[RADIUS_REACH_OUTPUT][row].astype(np.int64)
                                           if self.has_radius_reach else None)))
        return results

    def __repr__(self) -> str:
        return (f"BranchCompleter({str(self.path)!r}, variant={self.variant!r}, input_points={self.input_points}, "
                f"dense_points={self.dense_points}, format_version={self.format_version})")
