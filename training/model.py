"""Joint branch completion and skeletonization: an AdaPoinTr backbone plus a skeleton branch.

The architecture follows DESIGN.md section 5 (suptimq/Real-Sim_3D_Branch_Completion, Sim2Real/):

    partial (B, N, 3)
      -> DGCNN grouper: FPS N -> 512 -> 256 proxies, edge-conv features (k = 16, 128-d)
      -> geometry-aware transformer encoder (384-d, depth 6; block 1 graph attention, k = 8)
      -> global feature (384 -> 1024 -> 1024, max over tokens)
      -> 512 coarse points from the global feature + FPS(partial, 256) = 768 candidates
         (option coarse_from_proxies: the 512 are offsets from the 256 proxies instead)
      -> query ranking (sigmoid score), top 512 = ``coarse``
      -> completion queries -> decoder (depth 8, cross-attends the encoder) -> dense head:
         32 offsets per query added to its coarse point = ``dense`` (B, 16384, 3)
      -> skeleton queries -> a second decoder -> skeleton head: 100 softmax weights over the
         512 coarse points (Point2Skeleton) = ``skeleton`` (B, 100, 3), ``skeleton_radii`` (B, 100)

Decisions where the design is silent (also in the class docstrings):

- The ranking score multiplies the generated queries, so the ranking MLP receives a gradient
  (with a plain top-k selection it would receive none).
- Graph attention (first encoder block, first decoder layer) is AdaPoinTr's merge of attention
  and a kNN edge branch: Linear(cat(attention, max_k LeakyReLU(Linear(cat(nbr - q, q))))).
- Denoising (training only, completion decoder only): ``denoise_queries`` FPS input points,
  jittered, become extra queries. A normal query neither attends to them nor takes them as graph
  neighbours, and the dense head's query-global feature is pooled over normal queries only, so
  normal outputs do not depend on them (tested).
- No batch norm anywhere: outputs of one cloud never depend on the rest of the batch.

Everything is plain PyTorch with static shapes in eval mode (ONNX opset 17: top-k kNN, gathers).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import torch
from torch import nn
from torch.nn import functional as F

from training import ops

Tuple3 = tuple[int, int, int]
# ModelConfig.dense_outside_skeleton_gradient
PUSH_GRADIENTS = ("full", "detached", "straight_through", "straight_through_with_tube")


@dataclass(frozen=True)
class ModelConfig:
    """Every size of the completion model and the discriminator; defaults are the paper's numbers."""

    input_points: int = 2048
    grouper_points: tuple[int, int] = (512, 256)
    grouper_k: int = 16
    grouper_dim: int = 128
    encoder_dim: int = 384
    encoder_depth: int = 6
    heads: int = 6
    mlp_ratio: float = 2.0
    knn_k: int = 8
    global_dim: int = 1024
    coarse_points: int = 512
    coarse_hidden: int = 1024
    # False: the published coarse head, coarse_points regressed from the global feature alone. True:
    # coarse_points / grouper_points[1] offsets per encoder proxy, from its token and the global
    # feature, added to the proxy: the coarse points start on the scan instead of at random.
    coarse_from_proxies: bool = False
    fps_queries: int = 256
    queries: int = 512
    ranking_hidden: int = 256
    query_hidden: int = 1024
    decoder_depth: int = 8
    dense_points: int = 16384
    dense_hidden: int = 512
    # False: the published head, all dense points generated. True: the last input_points dense points
    # are the input itself (PoinTr's concatenation), so the head only generates what the scan lacks.
    dense_keeps_input: bool = False
    # False: the published head, one MLP emits every offset of a query at once (nothing makes them a
    # surface). True: PoinTr's two folds, each offset a function of the query feature and its own place on
    # a fixed disk of dense_per_query points, so a query's points form a 2D patch (docs/training.md, run 15).
    dense_folding: bool = False
    # False: the published heads, the dense points independent of the skeleton. True: every generated dense
    # point that lies inside the model's own skeleton tube moves out onto its surface
    # (ops.push_out_of_tube), so the completion cannot fill a branch, and the chamfer on the dense points
    # trains the skeleton's radii (as dense_outside_skeleton_gradient allows). Measured (docs/training.md,
    # runs 26-29): it removes the thick branches' thin bias, not the diameter error, which becomes the
    # radii's. Needs skeleton.
    dense_outside_skeleton: bool = False
    # How the dense chamfer's gradient passes the push. "full": the push is differentiable in the points,
    # centres and radii, so the chamfer also trains the skeleton it pushes onto, lopsidedly: a tube too
    # wide is pulled in through every point it holds, one too narrow out through the few that fall
    # inside it. "detached": centres and radii are detached, so only the skeleton losses train them.
    # "straight_through": forward the push, backward the identity in the points: a point pushed onto a
    # tube too narrow is still pulled out through it (under "full" and "detached" a point inside the
    # tube has no radial gradient and stays there). "straight_through_with_tube": the points straight
    # through, and the centres and radii get the gradient "full" gives them, so the chamfer still trains
    # the tube it pushes onto. Needs the push.
    # Measured (docs/training.md, runs 34-39): detached, better radii and worse diameters; straight
    # through (training/configs/small_push.toml), the closest diameters on unseen trees, 1.05x-1.15x
    # the scan's error over three seeds; straight through with the tube, thinner (1.42x).
    dense_outside_skeleton_gradient: str = "full"
    skeleton_points: int = 100
    skeleton_hidden: tuple[int, int] = (512, 256)
    # False: the published radii, each the weighted mean distance of the coarse points from the skeleton,
    # thick wherever the coarse points are loose (docs/training.md, session 23). True: a head per skeleton
    # point scales that radius by exp(c) from its own feature and the radius itself. The published radius
    # is still trained by the published losses (training also returns it as skeleton_base_radii); the
    # head, which sees it detached, by loss.skeleton_radius, so that term has no gradient in the centres
    # (it does train the skeleton decoder, whose features the head reads; SkeletonHead).
    skeleton_radius_head: bool = False
    # 0: the radius head sees its skeleton point's pooled feature, place and published radius. k > 0: also
    # the log distances to the k nearest input (scan) points, nearest first: where the branch was scanned,
    # the one direct sight of its surface (the coarse points behind the published radius are generated).
    # Needs skeleton_radius_head. Measured (docs/training.md, run 33): the same diameters, radii further off.
    skeleton_radius_scan_neighbours: int = 0
    # 0: off. k > 0: the radius head also sees the log square roots of the covariance eigenvalues of its
    # skeleton point's k nearest input points (ops.neighbourhood_eigenvalues): along a branch one follows
    # the axis and two the cross-section, growing with the radius, with no centre needed. On 20 unseen
    # trees the cross-section's follow the true base radius (log correlation 0.75 at k = 64) better than
    # the radii of a head trained without them (0.42), though they too flatten from 20 mm. Measured
    # (docs/training.md, run 43): a head trained with them reads base radii no closer (0.35, on training
    # trees too) and the same diameters with worse angles. Needs skeleton_radius_head.
    skeleton_radius_scan_spread: int = 0
    # False: the published centres, each a convex combination of the coarse points, so inside their hull:
    # where the completion leans to the scanned side (the thick bases, docs/training.md session 32) the
    # centres lie about a radius off the axis. True: a head adds to each centre an offset from its pooled
    # feature, the global feature and its place (at most SkeletonHead.CENTRE_OFFSET_LIMIT per axis, zero at
    # the start), so the skeleton losses can move it out of the hull onto the axis. Needs skeleton.
    # Measured (docs/training.md, run 44): the offsets grow to 3 mm and bring the centres only 0.2 mm
    # nearer the axis; with them zeroed the same weights read diameters 0.08 mm further. Against its
    # control (run 45) it reads 0.61 mm closer at epoch 14, 0.19 at epoch 16 and 0.37 with four epochs'
    # weights averaged: ahead each time on that seed, but at seed 2 (run 47) it reads 0.84 mm further than
    # run 44 at epoch 14 and no closer than the seed-1 control at epochs 14 and 16, so it stays off.
    skeleton_centre_offset: bool = False
    # False: off. True: each centre moves onto the axis of the circle that the scan's points around it fit
    # (ops.slab_circle_fit: the points within skeleton_scan_circle_half_length along the centre's local
    # axis and skeleton_scan_circle_reach across it, normalised units), skeleton_scan_circle_iterations
    # times, and wherever a circle fits its radius replaces the head's. No gradient passes the circles (the
    # skeleton losses still train the centres they start from). Why: near the junction the published
    # centres lie about a radius off the axis and the head reads thick bases a fifth thin, where these
    # circles read them within 5 % (session 38, docs/training.md). Needs skeleton_radius_head.
    skeleton_scan_circle: bool = False
    skeleton_scan_circle_half_length: float = 0.01
    skeleton_scan_circle_reach: float = 0.06
    # Wider reaches tried in turn, from the same start, for the centres that no narrower one fits a
    # circle around: a thick branch's circle is wider than skeleton_scan_circle_reach, and a wide window
    # around a thin one takes in its neighbours' points and reads it thick (session 39, docs/training.md).
    # Tried in eval mode only (export, training.evaluate, validation), never in a training step: trained
    # with them, run 53 read validation 0.31 mm further than run 52, trained without them (session 43).
    skeleton_scan_circle_wider_reaches: tuple[float, ...] = ()
    skeleton_scan_circle_iterations: int = 2
    # 0: each slab lies across the centre's local axis (ops.local_axes: toward its nearest other centre).
    # > 0: across the scan's own direction within this radius of the centre (ops.scan_axes; normalised
    # units), the local axis where too few points lie there. Why: in the diameter window the skeleton's
    # local axes lean a median 25-27 degrees off the true branch's, the scan's within 0.1 a median 3, and a
    # slab tilted off the axis cuts an ellipse, read thick (session 49, docs/training.md). It adds no
    # weights, so an export can read a checkpoint trained without it (--model-setting).
    skeleton_scan_circle_axis_radius: float = 0.0
    skeleton: bool = True
    denoise_queries: int = 64
    denoise_noise_std: float = 0.01  # AdaPoinTr's jitter on unit-sphere coordinates
    denoise_noise_clip: float = 0.05
    discriminator_centres: tuple[int, int] = (512, 128)
    discriminator_radii: tuple[tuple[float, ...], tuple[float, ...]] = ((0.1, 0.2, 0.4), (0.2, 0.4, 0.8))
    discriminator_samples: tuple[tuple[int, ...], tuple[int, ...]] = ((16, 32, 128), (32, 64, 128))
    discriminator_mlps: tuple[tuple[Tuple3, ...], tuple[Tuple3, ...]] = (
        ((32, 32, 64), (64, 64, 128), (64, 96, 128)),
        ((64, 64, 128), (128, 128, 256), (128, 128, 256)),
    )
    discriminator_global_mlp: tuple[int, ...] = (256, 512, 1024)
    discriminator_head: tuple[int, ...] = (512, 256)

    def __post_init__(self) -> None:
        problems = []
        if not self.input_points >= self.grouper_points[0] >= self.grouper_points[1] > 0:
            problems.append(f"need input_points >= grouper_points[0] >= grouper_points[1] > 0, got "
                            f"{self.input_points}, {self.grouper_points}")
        if self.grouper_dim % 16:
            problems.append(f"grouper_dim {self.grouper_dim} must be a multiple of 16 (group norm of 4 groups)")
        if self.encoder_dim % self.heads:
            problems.append(f"encoder_dim {self.encoder_dim} is not divisible by heads {self.heads}")
        if self.fps_queries > self.input_points or self.denoise_queries > self.input_points:
            problems.append("fps_queries and denoise_queries must not exceed input_points")
        if self.coarse_from_proxies and self.coarse_points % self.grouper_points[1]:
            problems.append(f"coarse_points {self.coarse_points} is not a multiple of the proxy count "
                            f"grouper_points[1] {self.grouper_points[1]} (coarse_from_proxies)")
        for option in ("dense_outside_skeleton", "skeleton_radius_head", "skeleton_centre_offset"):
            if getattr(self, option) and not self.skeleton:
                problems.append(f"{option} needs the skeleton branch (skeleton = true)")
        if self.dense_outside_skeleton_gradient not in PUSH_GRADIENTS:
            problems.append(f"dense_outside_skeleton_gradient {self.dense_outside_skeleton_gradient!r} is not one "
                            f"of {', '.join(PUSH_GRADIENTS)}")
        elif self.dense_outside_skeleton_gradient != "full" and not self.dense_outside_skeleton:
            problems.append("dense_outside_skeleton_gradient needs the push (dense_outside_skeleton = true)")
        if self.skeleton_radius_scan_neighbours and not self.skeleton_radius_head:
            problems.append("skeleton_radius_scan_neighbours needs the radius head (skeleton_radius_head = true)")
        if not 0 <= self.skeleton_radius_scan_neighbours <= self.input_points:
            problems.append(f"skeleton_radius_scan_neighbours {self.skeleton_radius_scan_neighbours} must be in "
                            f"0..input_points {self.input_points}")
        if self.skeleton_scan_circle and not self.skeleton_radius_head:
            problems.append("skeleton_scan_circle needs the radius head (skeleton_radius_head = true)")
        if self.skeleton_scan_circle and not (self.skeleton_scan_circle_half_length > 0
                                              and self.skeleton_scan_circle_reach > 0
                                              and self.skeleton_scan_circle_iterations >= 1):
            problems.append("skeleton_scan_circle needs half_length > 0, reach > 0 and iterations >= 1, got "
                            f"{self.skeleton_scan_circle_half_length}, {self.skeleton_scan_circle_reach}, "
                            f"{self.skeleton_scan_circle_iterations}")
        if self.skeleton_scan_circle_axis_radius < 0:
            problems.append(f"skeleton_scan_circle_axis_radius {self.skeleton_scan_circle_axis_radius} must be >= 0")
        reaches = (self.skeleton_scan_circle_reach, *self.skeleton_scan_circle_wider_reaches)
        if any(wider <= narrower for narrower, wider in zip(reaches, reaches[1:])):
            problems.append(f"skeleton_scan_circle_wider_reaches {self.skeleton_scan_circle_wider_reaches} must "
                            f"each be wider than the last, from skeleton_scan_circle_reach {reaches[0]}")
        if self.skeleton_radius_scan_spread and not self.skeleton_radius_head:
            problems.append("skeleton_radius_scan_spread needs the radius head (skeleton_radius_head = true)")
        if self.skeleton_radius_scan_spread and not 3 <= self.skeleton_radius_scan_spread <= self.input_points:
            problems.append(f"skeleton_radius_scan_spread {self.skeleton_radius_scan_spread} must be 0 or in "
                            f"3..input_points {self.input_points} (a covariance of fewer points is flat)")
        if not 0 < self.queries <= self.coarse_points + self.fps_queries:
            problems.append(f"queries {self.queries} must be in 1..coarse_points + fps_queries")
        if self.generated_points <= 0 or self.generated_points % self.queries:
            kept = f" minus input_points {self.input_points}" if self.dense_keeps_input else ""
            problems.append(f"dense_points {self.dense_points}{kept} is not a positive multiple of queries "
                            f"{self.queries}")
        if self.knn_k > self.queries or self.knn_k > self.grouper_points[1] or self.grouper_k > self.grouper_points[1]:
            problems.append("knn_k and grouper_k must not exceed the token and query counts")
        if len(self.discriminator_centres) != len(self.discriminator_radii) or any(
                len(r) != len(s) or len(r) != len(m) for r, s, m in
                zip(self.discriminator_radii, self.discriminator_samples, self.discriminator_mlps)):
            problems.append("discriminator centres, radii, samples and mlps disagree in length")
        if problems:
            raise ValueError("ModelConfig: " + "; ".join(problems))

    @property
    def generated_points(self) -> int:
        """Dense points the dense head generates: all of them, or all but the kept input."""
        return self.dense_points - (self.input_points if self.dense_keeps_input else 0)

    @property
    def dense_per_query(self) -> int:
        """Offsets the dense head emits per query (32 in the paper)."""
        return self.generated_points // self.queries

    @classmethod
    def paper(cls) -> "ModelConfig":
        """The published sizes (the defaults)."""
        return cls()

    @classmethod
    def tiny(cls, **overrides) -> "ModelConfig":
        """The tiny size of training/configs/tiny.toml (tests and smoke runs), with overrides."""
        from training.config import load_config

        return replace(load_config("tiny").model, **overrides)

    def to_dict(self) -> dict:
        """Plain dict (tuples stay tuples; JSON turns them into lists, which from_dict accepts)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "ModelConfig":
        """Inverse of to_dict; lists become tuples and an unknown key is an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"ModelConfig: unknown keys {unknown}")
        return cls(**{key: _tuples(value) for key, value in values.items()})


def _tuples(value):
    """Nested lists -> nested tuples."""
    return tuple(_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value


def mlp(dims: list[int] | tuple[int, ...], activation: type[nn.Module] = nn.GELU) -> nn.Sequential:
    """Linear layers of the given widths with an activation between them (none after the last)."""
    layers: list[nn.Module] = []
    for index, (width_in, width_out) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(width_in, width_out))
        if index < len(dims) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


def gather_rows(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (B, N, C), index (B, M) -> (B, M, C)."""
    return ops.gather_points(values, index)


# ----------------------------------------------------------------------------- grouper


class EdgeConv(nn.Module):
    """DGCNN edge convolution: max over k of LeakyReLU(GroupNorm(Linear(cat(f_nbr - f_q, f_q))))."""

    def __init__(self, dim_in: int, dim_out: int, k: int):
        super().__init__()
        self.k = k
        self.linear = nn.Linear(2 * dim_in, dim_out, bias=False)
        self.norm = nn.GroupNorm(4, dim_out)

    def forward(self, query_xyz, query_features, reference_xyz, reference_features):
        """query (B, M, 3) + (B, M, C), reference (B, N, 3) + (B, N, C) -> (B, M, dim_out)."""
        _, index = ops.knn(query_xyz, reference_xyz, self.k)
        neighbours = ops.gather_neighbours(reference_features, index)  # B M k C
        centre = query_features.unsqueeze(2).expand_as(neighbours)
        edges = self.linear(torch.cat([neighbours - centre, centre], dim=-1))  # B M k D
        edges = self.norm(edges.permute(0, 3, 1, 2))  # B D M k
        return F.leaky_relu(edges, 0.2).amax(dim=-1).transpose(1, 2)


class DGCNNGrouper(nn.Module):
    """Point proxies: FPS N -> P1 -> P2 with four edge convolutions (AdaPoinTr's DGCNN_Grouper)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        d, k = config.grouper_dim, config.grouper_k
        self.points = config.grouper_points
        self.input_trans = nn.Linear(3, 8)
        self.layer1 = EdgeConv(8, d // 4, k)
        self.layer2 = EdgeConv(d // 4, d // 2, k)
        self.layer3 = EdgeConv(d // 2, d // 2, k)
        self.layer4 = EdgeConv(d // 2, d, k)

    @staticmethod
    def _downsample(xyz, features, count):
        """FPS to count points: (B, N, 3), (B, N, C) -> (B, count, 3), (B, count, C)."""
        index = ops.furthest_point_sample(xyz, count)
        return gather_rows(xyz, index), gather_rows(features, index)

    def forward(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3) -> proxy xyz (B, P2, 3), proxy features (B, P2, grouper_dim)."""
        f = self.input_trans(xyz)
        f = self.layer1(xyz, f, xyz, f)
        xyz_q, f_q = self._downsample(xyz, f, self.points[0])
        f = self.layer2(xyz_q, f_q, xyz, f)
        xyz = xyz_q
        f = self.layer3(xyz, f, xyz, f)
        xyz_q, f_q = self._downsample(xyz, f, self.points[1])
        f = self.layer4(xyz_q, f_q, xyz, f)
        return xyz_q, f


# ----------------------------------------------------------------------------- attention


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention of query tokens over context tokens, with an optional mask."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.proj = nn.Linear(dim, dim)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, D) -> (B, H, L, D / H)."""
        b, length, d = x.shape
        return x.reshape(b, length, self.heads, d // self.heads).transpose(1, 2)

    def forward(self, x, context, blocked=None):
        """x (B, M, D), context (B, N, D), blocked (M, N) bool or None -> (B, M, D)."""
        q, k, v = self._split(self.q(x)), self._split(self.k(context)), self._split(self.v(context))
        scores = (q @ k.transpose(-2, -1)) * self.scale
        if blocked is not None:
            scores = scores.masked_fill(blocked, float("-inf"))
        out = scores.softmax(dim=-1) @ v  # B H M D/H
        return self.proj(out.transpose(1, 2).reshape(x.shape))


class GraphFeature(nn.Module):
    """Local edge branch of graph attention: max_k LeakyReLU(Linear(cat(nbr - q, q)))."""

    def __init__(self, dim: int):
        super().__init__()
        self.linear = nn.Linear(2 * dim, dim)

    def forward(self, x, context, knn_index):
        """x (B, M, D), context (B, N, D), knn_index (B, M, k) into context -> (B, M, D)."""
        neighbours = ops.gather_neighbours(context, knn_index)
        centre = x.unsqueeze(2).expand_as(neighbours)
        edges = self.linear(torch.cat([neighbours - centre, centre], dim=-1))
        return F.leaky_relu(edges, 0.2).amax(dim=2)


class AttentionUnit(nn.Module):
    """Attention, or graph attention (attention merged with the kNN edge branch) when graph=True."""

    def __init__(self, dim: int, heads: int, graph: bool):
        super().__init__()
        self.attention = MultiHeadAttention(dim, heads)
        self.graph = GraphFeature(dim) if graph else None
        self.merge = nn.Linear(2 * dim, dim) if graph else None

    def forward(self, x, context, knn_index=None, blocked=None):
        """x (B, M, D), context (B, N, D), knn_index (B, M, k) used only by graph units -> (B, M, D)."""
        out = self.attention(x, context, blocked)
        if self.graph is None:
            return out
        return self.merge(torch.cat([out, self.graph(x, context, knn_index)], dim=-1))


class FeedForward(nn.Module):
    """Transformer MLP: Linear -> GELU -> Linear with hidden width dim * mlp_ratio."""

    def __init__(self, dim: int, mlp_ratio: float):
        super().__init__()
        self.net = mlp([dim, int(dim * mlp_ratio), dim])

    def forward(self, x):
        """(B, L, D) -> (B, L, D)."""
        return self.net(x)


# ----------------------------------------------------------------------------- encoder


class EncoderBlock(nn.Module):
    """Pre-norm self-attention block; graph attention over k spatial neighbours when graph=True."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, graph: bool):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attention = AttentionUnit(dim, heads, graph)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, mlp_ratio)

    def forward(self, x, knn_index):
        """x (B, L, D), knn_index (B, L, k) -> (B, L, D)."""
        h = self.norm1(x)
        x = x + self.attention(h, h, knn_index)
        return x + self.ffn(self.norm2(x))


class GeometryAwareEncoder(nn.Module):
    """Proxy features + position embedding through depth blocks (the first one graph attention)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        d = config.encoder_dim
        self.k = config.knn_k
        self.input_proj = mlp([config.grouper_dim, d, d])
        self.pos_embed = mlp([3, 128, d])
        self.blocks = nn.ModuleList(
            EncoderBlock(d, config.heads, config.mlp_ratio, graph=(i == 0)) for i in range(config.encoder_depth))
        self.norm = nn.LayerNorm(d)

    def forward(self, xyz, features):
        """xyz (B, L, 3), features (B, L, grouper_dim) -> memory (B, L, D)."""
        _, knn_index = ops.knn(xyz, xyz, self.k)
        pos = self.pos_embed(xyz)
        x = self.input_proj(features)
        for block in self.blocks:
            x = block(x + pos, knn_index)
        return self.norm(x)


# ----------------------------------------------------------------------------- queries


class GlobalFeature(nn.Module):
    """Per-token lift (D -> G -> G) then max over tokens: (B, L, D) -> (B, G)."""

    def __init__(self, dim_in: int, dim_out: int):
        super().__init__()
        self.lift = mlp([dim_in, dim_out, dim_out])

    def forward(self, tokens):
        """(B, L, D) -> (B, G)."""
        return self.lift(tokens).amax(dim=1)


class CoarseHead(nn.Module):
    """Coarse points from the global feature alone (the published head): (B, G) -> (B, coarse_points, 3)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.points = config.coarse_points
        self.net = mlp([config.global_dim, config.coarse_hidden, 3 * config.coarse_points])

    def forward(self, proxy_xyz, tokens, global_feature):
        """(B, P, 3), (B, P, D) unused (ProxyCoarseHead's signature), (B, G) -> (B, coarse_points, 3)."""
        return self.net(global_feature).reshape(-1, self.points, 3)


class ProxyCoarseHead(nn.Module):
    """Coarse points as offsets from the encoder proxies (SeedFormer's seeds from the scan's own points).

    Each proxy emits coarse_points / P offsets from MLP([token, global]); the offsets move it to
    where the branch continues or to its unseen side. (B, P, 3), (B, P, D), (B, G) -> (B, coarse_points, 3).
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.per_proxy = config.coarse_points // config.grouper_points[1]
        self.net = mlp([config.encoder_dim + config.global_dim, config.coarse_hidden, 3 * self.per_proxy])

    def forward(self, proxy_xyz, tokens, global_feature):
        """(B, P, 3), (B, P, D), (B, G) -> (B, P * per_proxy, 3), each proxy's points together."""
        batch, proxies = tokens.shape[:2]
        expanded = global_feature.unsqueeze(1).expand(-1, proxies, -1)
        offsets = self.net(torch.cat([tokens, expanded], dim=-1)).reshape(batch, proxies, self.per_proxy, 3)
        return (proxy_xyz.unsqueeze(2) + offsets).reshape(batch, -1, 3)


class QueryRanker(nn.Module):
    """Sigmoid score per candidate point; keeps the top `queries` candidates (AdaPoinTr)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.queries = config.queries
        h = config.ranking_hidden
        self.net = mlp([3, h, h, 1])

    def forward(self, candidates):
        """candidates (B, C, 3) -> kept points (B, Q, 3), their scores (B, Q, 1), best first."""
        scores = torch.sigmoid(self.net(candidates)).squeeze(-1)
        top, index = torch.topk(scores, self.queries, dim=1)
        return gather_rows(candidates, index), top.unsqueeze(-1)


class QueryGenerator(nn.Module):
    """Query features MLP([global, xyz] -> H -> H -> D): (B, G), (B, Q, 3) -> (B, Q, D)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        h = config.query_hidden
        self.net = mlp([config.global_dim + 3, h, h, config.encoder_dim])

    def forward(self, global_feature, xyz):
        """(B, G), (B, Q, 3) -> (B, Q, D)."""
        expanded = global_feature.unsqueeze(1).expand(-1, xyz.shape[1], -1)
        return self.net(torch.cat([expanded, xyz], dim=-1))


# ----------------------------------------------------------------------------- decoder


class DecoderBlock(nn.Module):
    """Self-attention over queries, cross-attention to the encoder memory, MLP (pre-norm)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, graph: bool):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.self_attention = AttentionUnit(dim, heads, graph)
        self.norm_q = nn.LayerNorm(dim)
        self.norm_memory = nn.LayerNorm(dim)
        self.cross_attention = AttentionUnit(dim, heads, graph)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, mlp_ratio)

    def forward(self, q, memory, self_index, cross_index, blocked=None):
        """q (B, Q, D), memory (B, L, D), kNN indices (B, Q, k) into q / memory -> (B, Q, D)."""
        h = self.norm1(q)
        q = q + self.self_attention(h, h, self_index, blocked)
        q = q + self.cross_attention(self.norm_q(q), self.norm_memory(memory), cross_index)
        return q + self.ffn(self.norm2(q))


class QueryDecoder(nn.Module):
    """Depth decoder blocks (the first with graph attention); the last `denoise` queries are masked."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.k = config.knn_k
        self.blocks = nn.ModuleList(
            DecoderBlock(config.encoder_dim, config.heads, config.mlp_ratio, graph=(i == 0))
            for i in range(config.decoder_depth))

    def _self_knn(self, xyz, denoise: int):
        """kNN among queries; a normal query only takes normal neighbours: (B, Q, 3) -> (B, Q, k)."""
        if denoise == 0:
            return ops.knn(xyz, xyz, self.k)[1]
        normal = xyz[:, : xyz.shape[1] - denoise]
        normal_index = ops.knn(normal, normal, self.k)[1]
        denoise_index = ops.knn(xyz[:, normal.shape[1]:], xyz, self.k)[1]
        return torch.cat([normal_index, denoise_index], dim=1)

    @staticmethod
    def _blocked(count: int, denoise: int, device) -> torch.Tensor | None:
        """(Q, Q) bool, True where a normal query (row) would see a denoising query (column)."""
        if denoise == 0:
            return None
        is_denoise = torch.arange(count, device=device) >= count - denoise
        return (~is_denoise).unsqueeze(1) & is_denoise.unsqueeze(0)

    def forward(self, q, q_xyz, memory, memory_xyz, denoise: int = 0):
        """q (B, Q, D) at q_xyz (B, Q, 3), memory (B, L, D) at memory_xyz (B, L, 3) -> (B, Q, D)."""
        self_index = self._self_knn(q_xyz, denoise)
        cross_index = ops.knn(q_xyz, memory_xyz, self.k)[1]
        blocked = self._blocked(q.shape[1], denoise, q.device)
        for block in self.blocks:
            q = block(q, memory, self_index, cross_index, blocked)
        return q


# ----------------------------------------------------------------------------- heads


def sunflower_disk(count: int) -> torch.Tensor:
    """count points (count, 2) spread evenly over the unit disk (Vogel's spiral): a folding seed of any size."""
    index = torch.arange(count, dtype=torch.float32) + 0.5
    radius = torch.sqrt(index / count)
    angle = index * (math.pi * (3.0 - math.sqrt(5.0)))
    return torch.stack([radius * torch.cos(angle), radius * torch.sin(angle)], dim=-1)


class FoldingOffsets(nn.Module):
    """PoinTr's two folds: (B, Q, D) features -> (B, Q, S, 3) offsets, each a function of the feature and a disk point.

    A concatenation followed by a linear layer is written as the sum of two linear layers, so the
    (B, Q, S, D) concatenation is never built.
    """

    def __init__(self, dim: int, hidden: int, count: int):
        super().__init__()
        self.register_buffer("seed", sunflower_disk(count), persistent=False)
        self.first_feature, self.first_seed = nn.Linear(dim, hidden), nn.Linear(2, hidden, bias=False)
        self.first = nn.Sequential(nn.GELU(), mlp([hidden, hidden, 3]))
        self.second_feature, self.second_seed = nn.Linear(dim, hidden), nn.Linear(3, hidden, bias=False)
        self.second = nn.Sequential(nn.GELU(), mlp([hidden, hidden, 3]))

    def forward(self, feature):
        """feature (B, Q, D) -> offsets (B, Q, S, 3)."""
        per_query = feature.unsqueeze(2)
        folded = self.first(self.first_feature(per_query) + self.first_seed(self.seed))
        return self.second(self.second_feature(per_query) + self.second_seed(folded))


class DenseHead(nn.Module):
    """S offsets per query added to its point: (B, Q, D), (B, Q, 3) -> (B, Q, S, 3).

    A query-global feature (lift + max over the first `normal` queries) joins each query, as in
    AdaPoinTr's rebuild head; pooling over normal queries only keeps denoising queries out. The
    offsets come from one MLP (published) or from two folds of a disk (``dense_folding``).
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        d, s = config.encoder_dim, config.dense_per_query
        self.per_query = s
        self.global_feature = GlobalFeature(d, config.global_dim)
        self.reduce = nn.Linear(config.global_dim + d + 3, d)
        self.offsets = (FoldingOffsets(d, config.dense_hidden, s) if config.dense_folding
                        else mlp([d, config.dense_hidden, 3 * s]))

    def forward(self, q, xyz, normal: int):
        """q (B, Q, D), xyz (B, Q, 3), normal = queries pooled for the global feature -> (B, Q, S, 3)."""
        pooled = self.global_feature(q[:, :normal]).unsqueeze(1).expand(-1, q.shape[1], -1)
        feature = self.reduce(torch.cat([pooled, q, xyz], dim=-1))
        offsets = self.offsets(feature).reshape(q.shape[0], q.shape[1], self.per_query, 3)
        return xyz.unsqueeze(2) + offsets


def scan_log_distances(centres: torch.Tensor, scan: torch.Tensor, k: int) -> torch.Tensor:
    """(B, K, 3) centres, (B, N, 3) scan -> (B, K, k) log distances to the k nearest scan points, nearest first."""
    square, _ = ops.knn(centres, scan, k)
    return 0.5 * square.clamp_min(1e-12).log()


# Below this (squared normalised units; 1e-4 of the unit sphere, a few hundredths of a mm) a spread is noise.
SCAN_SPREAD_FLOOR = 1e-8


def scan_log_spread(centres: torch.Tensor, scan: torch.Tensor, k: int) -> torch.Tensor:
    """(B, K, 3) centres, (B, N, 3) scan -> (B, K, 3) log sqrt of their k nearest scan points' covariance eigenvalues.

    The eigenvalues are floored at SCAN_SPREAD_FLOOR, so a flat or single-point neighbourhood stays finite.
    """
    eigenvalues = ops.neighbourhood_eigenvalues(centres, scan, k)
    return 0.5 * eigenvalues.clamp_min(SCAN_SPREAD_FLOOR).log()


def onto_scan_circle(centres: torch.Tensor, scan: torch.Tensor, half_length: float, reaches: tuple[float, ...],
                     iterations: int, axis_radius: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, K, 3) centres, (B, N, 3) scan -> (B, K, 3) shift onto their scan circles' axes, (B, K) radius, reach.

    Each iteration fits ops.slab_circle_fit around the centres moved so far, across the centres' own
    local axes (ops.local_axes, fixed at the start; with axis_radius > 0 turned onto the scan's direction
    within that radius of each centre, ops.scan_axes), and moves each centre with a valid fit by its shift;
    radius is the last iteration's (0 where none fits). Each further reach (widening) starts again from the
    centres, and gives its shift and radius to the centres that it fits and no narrower reach did. reach
    (B, K) int64 says which: 1 + the index in reaches of the one that fitted, 0 where none did. No gradient.
    """
    with torch.no_grad():
        axes, _ = ops.local_axes(centres)
        if axis_radius > 0:
            axes, _ = ops.scan_axes(scan, centres, axes, axis_radius)
        shift, radius, valid = _onto_scan_circle_within(centres, scan, axes, half_length, reaches[0], iterations)
        reach = valid.long()
        for number, wider in enumerate(reaches[1:], start=2):
            wider_shift, wider_radius, wider_valid = _onto_scan_circle_within(centres, scan, axes, half_length, wider,
                                                                              iterations)
            taken = wider_valid & (reach == 0)
            shift = torch.where(taken.unsqueeze(-1), wider_shift, shift)
            radius = torch.where(taken, wider_radius, radius)
            reach = torch.where(taken, torch.full_like(reach, number), reach)
        return shift, radius, reach


def _onto_scan_circle_within(centres, scan, axes, half_length: float, reach: float, iterations: int):
    """onto_scan_circle at one reach, along the given (B, K, 3) axes."""
    shift = torch.zeros_like(centres)
    for _ in range(iterations):
        radius, step, valid = ops.slab_circle_fit(scan, centres + shift, axes, half_length, reach)
        shift = shift + step
    return shift, radius, valid


class SkeletonHead(nn.Module):
    """Point2Skeleton: K softmax weights over the Q coarse points give skeleton points and radii.

    skeleton_j = sum_i w_ij p_i (a convex combination, so inside the coarse hull), plus, with
    config.skeleton_centre_offset, an offset from its pooled feature sum_i w_ij q_i, the global feature and
    its place (at most CENTRE_OFFSET_LIMIT per axis); base radius_j = sum_i w_ij min_l |p_i - skeleton_l|
    (non-negative); with config.skeleton_radius_head the radius is base_j exp(c_j), c_j from the skeleton
    point's pooled feature, the global feature, its place and log base_j (and, with
    config.skeleton_radius_scan_neighbours = k, the log distances to its k nearest scan points; with
    config.skeleton_radius_scan_spread = k, the log spread of its k nearest scan points, scan_log_spread).
    With config.skeleton_scan_circle each centre then moves onto the axis of the scan's circle around it
    (onto_scan_circle; its wider reaches in eval mode only), the base is taken from the moved centres, and
    wherever a circle fits its radius replaces the head's (which the radius loss then trains only where none
    fits). The weights, place and base are detached, so the radius loss's gradient reaches neither the
    centres nor the published radius directly; through q and the global feature it reaches the skeleton
    decoder and the encoder, which the centres depend on too.
    """

    # Only a guard against overflow on scans unlike the training data: a bound that training can reach
    # stops the head (under e^+-2 via tanh, run 30's early, too thick base radii held c on the flat part).
    RADIUS_SCALE_LOG_LIMIT = 8.0
    # Normalised units (the unit sphere): a few radii of the thickest bases (about 0.04), so a bound only
    # against scans unlike the training data, as the radius's is.
    CENTRE_OFFSET_LIMIT = 0.1

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.net = mlp([config.global_dim + config.encoder_dim + 3, *config.skeleton_hidden, config.skeleton_points])
        self.radius_scale = None
        self.scan_neighbours = config.skeleton_radius_scan_neighbours
        self.scan_spread = config.skeleton_radius_scan_spread
        self.scan_circle = config.skeleton_scan_circle
        self.scan_circle_window = (config.skeleton_scan_circle_half_length,
                                   (config.skeleton_scan_circle_reach, *config.skeleton_scan_circle_wider_reaches),
                                   config.skeleton_scan_circle_iterations)
        self.scan_circle_axis_radius = config.skeleton_scan_circle_axis_radius
        self.centre_offset = None
        if config.skeleton_centre_offset:
            self.centre_offset = mlp([config.global_dim + config.encoder_dim + 3, *config.skeleton_hidden, 3])
            # Zero at the start, so the head begins as the published centres.
            nn.init.zeros_(self.centre_offset[-1].weight)
            nn.init.zeros_(self.centre_offset[-1].bias)
        if config.skeleton_radius_head:
            spread_features = 3 if self.scan_spread else 0
            features = config.global_dim + config.encoder_dim + 4 + self.scan_neighbours + spread_features
            self.radius_scale = mlp([features, *config.skeleton_hidden, 1])
            # Zero at the start, so the head begins as the published radius.
            nn.init.zeros_(self.radius_scale[-1].weight)
            nn.init.zeros_(self.radius_scale[-1].bias)

    def forward(self, global_feature, q, xyz, partial, scan=None):
        """(B, G), q (B, Q, D), xyz (B, Q, 3) -> skeleton (B, K, 3), radii (B, K), weights (B, Q, K), base radii (B, K),
        with config.skeleton_scan_circle radius_reach (B, K) int64, onto_scan_circle's reach of the circle
        whose radius it is (0: the head's), else None, and the radius head's own estimates (B, K) (the radii
        where no circle gives them; the base radii without the head).

        partial (B, N, 3), the input scan, is read only with config.skeleton_radius_scan_neighbours,
        config.skeleton_radius_scan_spread or config.skeleton_scan_circle; scan (B, S, 3), normalised as partial,
        is what the circles are fitted to instead where given (None: partial).
        """
        expanded = global_feature.unsqueeze(1).expand(-1, q.shape[1], -1)
        weights = self.net(torch.cat([expanded, q, xyz], dim=-1)).softmax(dim=1)
        skeleton = weights.transpose(1, 2) @ xyz
        if self.centre_offset is not None:
            features = torch.cat([self._pooled_features(global_feature, q, weights), skeleton], dim=-1)
            skeleton = skeleton + self.CENTRE_OFFSET_LIMIT * torch.tanh(self.centre_offset(features))
        circle_reach = None
        if self.scan_circle:
            half_length, reaches, iterations = self.scan_circle_window
            circle_scan = partial if scan is None else scan
            shift, circle_radius, circle_reach = onto_scan_circle(skeleton.detach(), circle_scan.detach(), half_length,
                                                                  reaches[:1] if self.training else reaches, iterations,
                                                                  axis_radius=self.scan_circle_axis_radius)
            skeleton = skeleton + shift
        nearest = ops.square_distances(xyz, skeleton).amin(dim=-1).clamp_min(1e-12).sqrt()  # B Q
        base = (weights.transpose(1, 2) @ nearest.unsqueeze(-1)).squeeze(-1)
        if self.radius_scale is None:
            return skeleton, base, weights, base, None, base
        fixed = base.detach()
        head_radii = fixed * self._radius_factor(global_feature, q, skeleton.detach(), weights.detach(), fixed, partial)
        radii = head_radii if circle_reach is None else torch.where(circle_reach > 0, circle_radius, head_radii)
        return skeleton, radii, weights, base, circle_reach, head_radii

    @staticmethod
    def _pooled_features(global_feature, q, weights):
        """(B, G), q (B, Q, D), weights (B, Q, K) -> (B, K, G + D): the global feature, each point's pooled q."""
        expanded = global_feature.unsqueeze(1).expand(-1, weights.shape[2], -1)
        return torch.cat([expanded, weights.transpose(1, 2) @ q], dim=-1)

    def _radius_factor(self, global_feature, q, skeleton, weights, base, partial):
        """exp(c) (B, K) of each skeleton point, from its pooled feature (B, K, D), the global one, its place and radius."""
        log_base = base.clamp_min(1e-6).log().unsqueeze(-1)
        features = [self._pooled_features(global_feature, q, weights), skeleton, log_base]
        if self.scan_neighbours:
            features.append(scan_log_distances(skeleton, partial.detach(), self.scan_neighbours))
        if self.scan_spread:
            features.append(scan_log_spread(skeleton, partial.detach(), self.scan_spread))
        log_scale = self.radius_scale(torch.cat(features, dim=-1)).squeeze(-1)
        return torch.exp(log_scale.clamp(-self.RADIUS_SCALE_LOG_LIMIT, self.RADIUS_SCALE_LOG_LIMIT))


# ----------------------------------------------------------------------------- model


def denoise_patches(centres: torch.Tensor, cloud: torch.Tensor, count: int) -> torch.Tensor:
    """The `count` nearest cloud points of each centre, flattened: (B, D, 3), (B, N, 3) -> (B, D * count, 3)."""
    _, index = ops.knn(centres, cloud, count)
    patches = ops.gather_neighbours(cloud, index)
    return patches.reshape(centres.shape[0], -1, 3)


class BranchCompletionModel(nn.Module):
    """AdaPoinTr completion plus an optional Point2Skeleton branch (DESIGN.md section 5).

    forward(partial (B, N, 3) normalised) returns:
      coarse (B, Q, 3), dense (B, dense_points, 3): the Q * S generated points, then, with
      config.dense_keeps_input, the N input points; with config.skeleton also skeleton (B, K, 3),
      skeleton_radii (B, K), skeleton_weights (B, Q, K: softmax over the Q coarse points), and with
      config.skeleton_scan_circle skeleton_radius_reach (B, K) int64: which reach's scan circle gave the
      radius (onto_scan_circle: 1 the trained reach, 2... the wider ones), 0 where it is the head's estimate.
    In training mode with denoise_queries D > 0 it also returns:
      denoise_centres (B, D, 3): the jittered FPS input points used as extra queries;
      denoise_pred (B, D * S, 3): the dense head's S points around each of them;
      denoise_target (B, D * T, 3): what denoise_pred should match under Chamfer distance. With
        `complete` given it is AdaPoinTr's target, the S nearest complete points of each centre
        (T = S); without it, the T = max(1, S * N // dense_points) nearest partial points of the
        clean centre (the partial patch covering about the same area).
    In training mode with config.skeleton_radius_head it also returns skeleton_base_radii (B, K): the
    published radius that the head corrects, for the published losses to train, and skeleton_head_radii
    (B, K): the head's estimate at every point, the scan circles' included (there skeleton_radii is theirs).
    """

    def __init__(self, config: ModelConfig = ModelConfig()):
        super().__init__()
        self.config = config
        self.grouper = DGCNNGrouper(config)
        self.encoder = GeometryAwareEncoder(config)
        self.global_feature = GlobalFeature(config.encoder_dim, config.global_dim)
        self.coarse_head = ProxyCoarseHead(config) if config.coarse_from_proxies else CoarseHead(config)
        self.ranker = QueryRanker(config)
        self.query_generator = QueryGenerator(config)
        self.decoder = QueryDecoder(config)
        self.dense_head = DenseHead(config)
        if config.skeleton:
            self.skeleton_query_generator = QueryGenerator(config)
            self.skeleton_decoder = QueryDecoder(config)
            self.skeleton_head = SkeletonHead(config)

    def _denoise_centres(self, partial):
        """Clean and jittered FPS input points: (B, N, 3) -> (B, D, 3), (B, D, 3)."""
        c = self.config
        clean = gather_rows(partial, ops.furthest_point_sample(partial, c.denoise_queries))
        noise = (torch.randn_like(clean) * c.denoise_noise_std).clamp(-c.denoise_noise_clip, c.denoise_noise_clip)
        return clean, clean + noise

    def _denoising(self, partial, complete, denoise_points):
        """(clean, jittered centres, target patches) for training, or None when denoising is off."""
        c = self.config
        if not self.training or c.denoise_queries == 0:
            return None
        clean, jittered = self._denoise_centres(partial)
        if denoise_points is not None:
            clean = jittered = denoise_points
        if complete is not None:
            target = denoise_patches(jittered, complete, c.dense_per_query)
        else:
            count = max(1, c.dense_per_query * partial.shape[1] // c.dense_points)
            target = denoise_patches(clean, partial, count)
        return jittered, target

    def forward(self, partial: torch.Tensor, complete: torch.Tensor | None = None,
                denoise_points: torch.Tensor | None = None, push_out_of_tube: bool = True,
                scan: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """partial (B, N, 3) -> dict (see the class docstring); complete / denoise_points: training only.

        push_out_of_tube False skips config.dense_outside_skeleton's push: training steps before
        [train] dense_outside_skeleton_from_epoch, while the radii are still wrong to push onto.
        scan (B, S, 3), normalised as partial (any S): the cloud config.skeleton_scan_circle fits its circles to,
        where given; None fits them to partial, as training does unless [train] circles_on_scan. The runtime
        passes the scan at full resolution, whose circles hold several times the resampled partial's points.
        """
        c = self.config
        proxy_xyz, proxy_features = self.grouper(partial)
        memory = self.encoder(proxy_xyz, proxy_features)
        global_feature = self.global_feature(memory)
        seeds = gather_rows(partial, ops.furthest_point_sample(partial, c.fps_queries))
        candidates = torch.cat([self.coarse_head(proxy_xyz, memory, global_feature), seeds], dim=1)
        coarse, scores = self.ranker(candidates)

        denoising = self._denoising(partial, complete, denoise_points)
        queries = self.query_generator(global_feature, coarse) * scores
        query_xyz, denoise = coarse, 0
        if denoising is not None:
            query_xyz = torch.cat([coarse, denoising[0]], dim=1)
            denoise = denoising[0].shape[1]
            queries = torch.cat([queries, self.query_generator(global_feature, denoising[0])], dim=1)
        q = self.decoder(queries, query_xyz, memory, proxy_xyz, denoise)
        points = self.dense_head(q, query_xyz, normal=c.queries)
        out = {"coarse": coarse}
        if c.skeleton:
            out.update(self._skeleton(global_feature, coarse, scores, memory, proxy_xyz, partial, scan))
        if c.dense_outside_skeleton and push_out_of_tube:
            points = self._pushed_out_of_tube(points, out["skeleton"], out["skeleton_radii"])

        dense = points[:, : c.queries].reshape(partial.shape[0], -1, 3)
        if c.dense_keeps_input:
            dense = torch.cat([dense, partial], dim=1)
        out["dense"] = dense
        if denoising is not None:
            out["denoise_centres"] = denoising[0]
            out["denoise_pred"] = points[:, c.queries:].reshape(partial.shape[0], -1, 3)
            out["denoise_target"] = denoising[1]
        return out

    def _pushed_out_of_tube(self, points, centres, radii):
        """(B, Q, P, 3) dense points -> the same, pushed out of the skeleton tube, with the configured gradient."""
        mode = self.config.dense_outside_skeleton_gradient
        if mode == "straight_through_with_tube":
            # The push of points held fixed carries the tube's gradient, the identity the points'.
            held = points.detach()
            return points + (self._pushed(held, centres, radii) - held)
        if mode != "full":
            centres, radii = centres.detach(), radii.detach()
        pushed = self._pushed(points, centres, radii)
        if mode == "straight_through":
            return points + (pushed - points).detach()
        return pushed

    @staticmethod
    def _pushed(points, centres, radii):
        """(B, Q, P, 3) dense points -> the same, pushed out of the (B, S, 3) centres' (B, S) radii tube."""
        return ops.push_out_of_tube(points.flatten(1, 2), centres, radii).reshape(points.shape)

    def _skeleton(self, global_feature, coarse, scores, memory, memory_xyz, partial, scan) -> dict[str, torch.Tensor]:
        """Skeleton branch: queries -> decoder -> Point2Skeleton head."""
        queries = self.skeleton_query_generator(global_feature, coarse) * scores
        q = self.skeleton_decoder(queries, coarse, memory, memory_xyz)
        skeleton, radii, weights, base, radius_reach, head_radii = self.skeleton_head(global_feature, q, coarse, partial,
                                                                                     scan)
        out = {"skeleton": skeleton, "skeleton_radii": radii, "skeleton_weights": weights}
        if radius_reach is not None:
            out["skeleton_radius_reach"] = radius_reach
        if self.training and self.config.skeleton_radius_head:
            out["skeleton_base_radii"] = base
            out["skeleton_head_radii"] = head_radii
        return out


# ----------------------------------------------------------------------------- discriminator


class SetAbstractionMSG(nn.Module):
    """PointNet++ multi-scale set abstraction: FPS centres, one ball query + shared MLP + max per radius."""

    def __init__(self, centres: int, radii, samples, dim_in: int, mlps):
        super().__init__()
        self.centres, self.radii, self.samples = centres, tuple(radii), tuple(samples)
        self.mlps = nn.ModuleList(mlp([dim_in + 3, *widths], lambda: nn.LeakyReLU(0.2)) for widths in mlps)
        self.dim_out = sum(widths[-1] for widths in mlps)

    def forward(self, xyz, features=None):
        """xyz (B, N, 3), features (B, N, C) or None -> centres (B, M, 3), features (B, M, dim_out)."""
        centres = gather_rows(xyz, ops.furthest_point_sample(xyz, self.centres))
        scales = []
        groups = ops.ball_query_scales(centres, xyz, list(zip(self.radii, self.samples)))
        for index, net in zip(groups, self.mlps):
            grouped = ops.gather_neighbours(xyz, index) - centres.unsqueeze(2)
            if features is not None:
                grouped = torch.cat([grouped, ops.gather_neighbours(features, index)], dim=-1)
            scales.append(F.leaky_relu(net(grouped), 0.2).amax(dim=2))
        return centres, torch.cat(scales, dim=-1)


class PointDiscriminator(nn.Module):
    """PointNet++ MSG discriminator, LeakyReLU 0.2, global max, MLP -> one logit per cloud (B,)."""

    def __init__(self, config: ModelConfig = ModelConfig()):
        super().__init__()
        self.levels = nn.ModuleList()
        dim = 0
        for centres, radii, samples, mlps in zip(config.discriminator_centres, config.discriminator_radii,
                                                 config.discriminator_samples, config.discriminator_mlps):
            self.levels.append(SetAbstractionMSG(centres, radii, samples, dim, mlps))
            dim = self.levels[-1].dim_out
        leaky = lambda: nn.LeakyReLU(0.2)  # noqa: E731
        self.global_mlp = mlp([dim + 3, *config.discriminator_global_mlp], leaky)
        self.head = mlp([config.discriminator_global_mlp[-1], *config.discriminator_head, 1], leaky)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (B, N, 3) -> logits (B,)."""
        xyz, features = points, None
        for level in self.levels:
            xyz, features = level(xyz, features)
        pooled = F.leaky_relu(self.global_mlp(torch.cat([xyz, features], dim=-1)), 0.2).amax(dim=1)
        return self.head(pooled).squeeze(-1)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
