"""PIFu (Saito et al. 2019): stacked-hourglass image filter + pixel-aligned implicit MLP.

One code path for the full-size network of the paper and small CPU variants (`PIFuConfig.small()`).
The default `PIFuConfig()` is the original PIFu filter and MLP exactly (checked structure: 4 stacks
x 256 channels, GroupNorm with 32 groups at every width, the `al` 1x1 convolutions that feed each
stack's output back into the next stack, MLP [257, 1024, 512, 256, 128, 1], depth fed as
z * (loadSize/2) / z_size = 1.28 z, occupancy 0 for points that project outside the image): 15.59 M
parameters with 4 input channels. The small variant keeps four older choices of its own, each a
config field of the same code path (see `PIFuConfig.small` and `LEGACY`).

Query convention (orthographic camera): points are given in normalised view coordinates
(x_n, y_n, z_n) in [-1, 1]: x_n = image column direction, z_n = up (image rows grow downwards, so
the sampling grid's vertical coordinate is -z_n), y_n = depth along the camera axis, scaled like
x_n. Features are sampled bilinearly with align_corners=True and the depth is appended as one
channel (times `depth_scale`), as in PIFu.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class PIFuConfig:
    """Network shape. The defaults are the original PIFu."""

    in_channels: int = 4
    stem_channels: int = 64
    hg_channels: int = 256
    stacks: int = 4
    hg_depth: int = 2
    mlp: list = field(default_factory=lambda: [257, 1024, 512, 256, 128, 1])
    norm_groups: int = 32
    variant: str = "C"
    # Feature maps at 1/feature_stride of the input. PIFu's 4 gives 128 px maps from its 512 px
    # images; our 128 px inputs at 4 give 32 px maps (150 um cells for a 4.8 mm view), coarse for
    # a spreading lamella, so the small variant may drop the stem's pool (2: 64 px maps).
    feature_stride: int = 4
    # Optional (not in PIFu): a global code of this many channels, the stack's feature map
    # averaged over the image and passed through a linear layer, appended to every query's MLP
    # input, so that the MLP can know image-wide facts such as which way the drop is turned
    # (the +phi / -phi views share one silhouette; see experiments/mirror_views.py). 0: off.
    global_channels: int = 0
    # With a global code: a head predicting the footprint's principal-axis direction from it
    # (an auxiliary target in training, see train.footprint_axes; unused in inference).
    turn_head: bool = False
    # GroupNorm groups: "fixed" = norm_groups at every width (PIFu: GroupNorm(32, C) even for C = 32);
    # "capped" = min(norm_groups, C // 4), what labkit's small variant was trained with.
    norm_rule: str = "fixed"
    # PIFu's `al` layers: previous + bl(ll) + al(tmp_out) between stacks (False: previous + bl(ll) + tmp_out).
    feedback_convs: bool = True
    # The depth channel is z_n * depth_scale: PIFu's DepthNormalizer gives (loadSize / 2) / z_size = 256 / 200.
    depth_scale: float = 1.28
    # PIFu multiplies the occupancy of points projecting outside [-1, 1]^2 of the image by 0.
    outside_zero: bool = True
    # Optional (not in PIFu): the network predicts each drop in one canonical turn (views whose
    # footprint axis has e sin 2 theta < 0 are trained with their targets mirrored in depth), and a
    # small strided CNN over the input image (position-aware, unlike the global code) tells which
    # way the drop is turned; queries of a view judged the other way are mirrored in depth (y -> -y).
    # The +phi / -phi views share one silhouette, so without it PIFu can only hedge between them.
    canonical_turn: bool = False
    # The input channels that classifier sees (None: all). A C model's classifier over its glare
    # channels and the mask only ([0, 1, 3]) decides the turn from the lateral LEDs' glare points
    # alone, the cue the paper's optics verify; the backlight's refraction pattern, which also
    # differs between the turns, is left to the occupancy network (see labkit.recon.turn).
    turn_channels: list | None = None

    @classmethod
    def small(cls, variant: str = "C", in_channels: int | None = None, feature_stride: int = 2,
              hg_depth: int = 2, global_channels: int = 0, turn_head: bool = False,
              canonical_turn: bool = False) -> "PIFuConfig":
        """The CPU-friendly variant bundled with labkit: 2 stacks x 64 channels, MLP [65, 256, 128, 64, 1],
        feature maps at 1/2 of the input. Each extra level of `hg_depth` halves the hourglass's
        coarsest map (2: 1/8 of the input, 16 px for 128 px images; 4: 4 px, a receptive field
        over the whole drop)."""
        from .families import get

        return cls(in_channels=in_channels or len(get(variant).channel_names({})), stem_channels=32,
                   hg_channels=64, stacks=2, hg_depth=hg_depth, mlp=[65 + global_channels, 256, 128, 64, 1],
                   norm_groups=8, variant=variant, feature_stride=feature_stride, global_channels=global_channels,
                   turn_head=turn_head, canonical_turn=canonical_turn, **LEGACY)

    @classmethod
    def from_dict(cls, d: dict) -> "PIFuConfig":
        """The config stored in a model file. Files written before the four PIFu-fidelity fields
        existed were all trained with labkit's older choices (`LEGACY`), so a missing field means that."""
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown PIFu config fields {sorted(unknown)}")
        return cls(**{**LEGACY, **d})

    def to_dict(self) -> dict:
        return asdict(self)


# labkit's small variant (and every model file written before these fields existed): GroupNorm
# groups capped at C/4, the stack output added back without PIFu's `al` conv, depth fed unscaled,
# no out-of-image rule. The bundled small models were trained so; PIFuConfig() is the original.
#: a canonical-turn model's classifier this sure of a view's turn answers with that turn alone
TURN_CERTAIN = 0.98

LEGACY = {"norm_rule": "capped", "feedback_convs": False, "depth_scale": 1.0, "outside_zero": False}


def _norm(ch: int, groups: int, rule: str) -> nn.GroupNorm:
    if rule == "fixed":
        return nn.GroupNorm(groups, ch)
    if rule == "capped":
        return nn.GroupNorm(min(groups, ch // 4) if ch >= 8 else 1, ch)
    raise ValueError(f"norm_rule must be 'fixed' or 'capped', got {rule!r}")


class ConvBlock(nn.Module):
    """PIFu's residual block: three 3x3 convs of out/2, out/4, out/4 channels, concatenated."""

    def __init__(self, cin: int, cout: int, norm: tuple[int, str]):
        super().__init__()
        c2, c4 = cout // 2, cout // 4
        self.n1, self.c1 = _norm(cin, *norm), nn.Conv2d(cin, c2, 3, 1, 1, bias=False)
        self.n2, self.c2 = _norm(c2, *norm), nn.Conv2d(c2, c4, 3, 1, 1, bias=False)
        self.n3, self.c3 = _norm(c4, *norm), nn.Conv2d(c4, cout - c2 - c4, 3, 1, 1, bias=False)
        self.skip = None if cin == cout else nn.Sequential(
            _norm(cin, *norm), nn.ReLU(True), nn.Conv2d(cin, cout, 1, bias=False))

    def forward(self, x):
        o1 = self.c1(F.relu(self.n1(x)))
        o2 = self.c2(F.relu(self.n2(o1)))
        o3 = self.c3(F.relu(self.n3(o2)))
        out = torch.cat([o1, o2, o3], 1)
        return out + (x if self.skip is None else self.skip(x))


class HourGlass(nn.Module):
    """Recursive hourglass: average-pool down, bicubic up, a ConvBlock skip at each level."""

    def __init__(self, depth: int, ch: int, norm: tuple[int, str]):
        super().__init__()
        self.up1 = ConvBlock(ch, ch, norm)
        self.low1 = ConvBlock(ch, ch, norm)
        self.low2 = HourGlass(depth - 1, ch, norm) if depth > 1 else ConvBlock(ch, ch, norm)
        self.low3 = ConvBlock(ch, ch, norm)

    def forward(self, x):
        up1 = self.up1(x)
        low = self.low3(self.low2(self.low1(F.avg_pool2d(x, 2, stride=2))))
        return up1 + F.interpolate(low, size=up1.shape[-2:], mode="bicubic", align_corners=True)


class HGFilter(nn.Module):
    """Stacked-hourglass filter: 7x7 stride-2 stem, pool to 1/4 resolution, `stacks` hourglasses.

    Returns the list of every stack's feature map (B, hg_channels, H/s, W/s), s = feature_stride
    (4 as in PIFu; 2 leaves out the pool). Between stacks the next input is, as in PIFu,
    previous + bl(ll) + al(tmp_out), with ll the stack's last activation (`merges` = PIFu's `bl`),
    tmp_out its output feature map (`tails` = `l`) and `al` a 1x1 conv (`feedbacks`; identity when
    `feedback_convs` is off).
    """

    def __init__(self, cfg: PIFuConfig):
        super().__init__()
        if cfg.feature_stride not in (2, 4):
            raise ValueError(f"feature_stride must be 2 or 4, got {cfg.feature_stride}")
        g, s, c = (cfg.norm_groups, cfg.norm_rule), cfg.stem_channels, cfg.hg_channels
        self.stem = nn.Sequential(nn.Conv2d(cfg.in_channels, s, 7, 2, 3), _norm(s, *g), nn.ReLU(True))
        pool = nn.AvgPool2d(2, 2) if cfg.feature_stride == 4 else nn.Identity()
        self.pre = nn.Sequential(ConvBlock(s, 2 * s, g), pool, ConvBlock(2 * s, 2 * s, g),
                                 ConvBlock(2 * s, c, g))
        self.hgs = nn.ModuleList()
        self.tails = nn.ModuleList()
        self.merges = nn.ModuleList()
        self.feedbacks = nn.ModuleList()
        for i in range(cfg.stacks):
            last = i == cfg.stacks - 1
            self.hgs.append(nn.Sequential(HourGlass(cfg.hg_depth, c, g), ConvBlock(c, c, g),
                                          nn.Conv2d(c, c, 1), _norm(c, *g), nn.ReLU(True)))
            self.tails.append(nn.Conv2d(c, c, 1))
            self.merges.append(nn.Identity() if last else nn.Conv2d(c, c, 1))
            self.feedbacks.append(nn.Conv2d(c, c, 1) if cfg.feedback_convs and not last else nn.Identity())

    def forward(self, img):
        x = self.pre(self.stem(img))
        feats = []
        for i, (hg, tail, merge, feedback) in enumerate(zip(self.hgs, self.tails, self.merges, self.feedbacks)):
            y = hg(x)
            f = tail(y)
            feats.append(f)
            if i < len(self.hgs) - 1:
                x = x + merge(y) + feedback(f)
        return feats


class SurfaceMLP(nn.Module):
    """PIFu's implicit function: 1x1 convs over points, the input re-concatenated at each hidden layer."""

    def __init__(self, widths: list[int]):
        super().__init__()
        self.layers = nn.ModuleList()
        w0 = widths[0]
        for i in range(len(widths) - 1):
            cin = widths[i] + (w0 if i > 0 else 0)
            self.layers.append(nn.Conv1d(cin, widths[i + 1], 1))

    def forward(self, feat):  # (B, C+1, P) -> (B, 1, P)
        y = feat
        for i, layer in enumerate(self.layers):
            y = layer(y if i == 0 else torch.cat([y, feat], 1))
            if i < len(self.layers) - 1:
                y = F.leaky_relu(y)
        return torch.sigmoid(y)


class PIFu(nn.Module):
    """Image -> occupancy at query points. See the module docstring for the coordinate convention."""

    def __init__(self, cfg: PIFuConfig):
        super().__init__()
        want = cfg.hg_channels + 1 + cfg.global_channels
        if cfg.mlp[0] != want:
            raise ValueError(f"MLP input {cfg.mlp[0]} must be hg_channels + 1 + global_channels = {want}")
        self.cfg = cfg
        self.filter = HGFilter(cfg)
        self.mlp = SurfaceMLP(cfg.mlp)
        self.global_code = (nn.Sequential(nn.Linear(cfg.hg_channels, cfg.global_channels), nn.ReLU())
                            if cfg.global_channels else None)
        if cfg.turn_head and not cfg.global_channels:
            raise ValueError("turn_head needs global_channels > 0")
        self.turn_head = nn.Linear(cfg.global_channels, 2) if cfg.turn_head else None
        if cfg.turn_channels is not None and not (cfg.turn_channels and all(
                0 <= c < cfg.in_channels for c in cfg.turn_channels)):
            raise ValueError(f"turn_channels {cfg.turn_channels} must be input channels 0..{cfg.in_channels - 1}")
        self.turn_classifier = (TurnClassifier(len(cfg.turn_channels or range(cfg.in_channels)))
                                if cfg.canonical_turn else None)

    def features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """Run the image filter once: (B, C, H, W) -> per-stack feature maps."""
        return self.filter(images)

    def query(self, feats: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Occupancy in [0, 1] of (B, P, 3) normalised points from one stack's features -> (B, P)."""
        grid = torch.stack([points[..., 0], -points[..., 2]], -1).unsqueeze(2)  # (B, P, 1, 2)
        sampled = F.grid_sample(feats, grid, mode="bilinear", align_corners=True).squeeze(-1)  # (B, C, P)
        z = points[..., 1].unsqueeze(1) * self.cfg.depth_scale
        parts = [sampled, z]
        if self.global_code is not None:
            code = self.global_code(feats.mean((2, 3)))  # (B, G)
            parts.append(code.unsqueeze(-1).expand(-1, -1, sampled.shape[-1]))
        occ = self.mlp(torch.cat(parts, 1)).squeeze(1)
        if self.cfg.outside_zero:
            xz = grid.squeeze(2)
            occ = occ * ((xz >= -1) & (xz <= 1)).all(-1).to(occ.dtype)
        return occ

    def turn(self, feats: torch.Tensor) -> torch.Tensor:
        """The turn head's (B, 2) estimate of the footprint axis (train.footprint_axes) from one stack's features."""
        return self.turn_head(self.global_code(feats.mean((2, 3))))

    def turn_logit(self, images: torch.Tensor) -> torch.Tensor | None:
        """(B,) logit that each input shows the drop in the canonical turn (None without a classifier)."""
        if self.turn_classifier is None:
            return None
        if self.cfg.turn_channels is not None:
            images = images[:, list(self.cfg.turn_channels)]
        return self.turn_classifier(images)

    def query_turned(self, feats: torch.Tensor, points: torch.Tensor, logit: torch.Tensor | None) -> torch.Tensor:
        """`query` for the drop as seen. (B, P, 3) -> (B, P).

        With p = sigmoid(logit) the classifier's belief that the view shows the canonical turn, the
        occupancy is the expectation p f(x, y, z) + (1 - p) f(x, -y, z) over the two turns: the
        canonical prediction, its depth mirror, or (where the input cannot tell) a front-back
        blend instead of a coin toss. Views the classifier is sure of (p or 1 - p above
        TURN_CERTAIN) cost one query, not two.
        """
        if logit is None:
            return self.query(feats, points)
        p = torch.sigmoid(logit.float()).to(points.dtype)[:, None]
        mirrored = torch.stack([points[..., 0], -points[..., 1], points[..., 2]], -1)
        if bool((p >= TURN_CERTAIN).all()):
            return self.query(feats, points)
        if bool((p <= 1 - TURN_CERTAIN).all()):
            return self.query(feats, mirrored)
        return p * self.query(feats, points) + (1 - p) * self.query(feats, mirrored)

    def forward(self, images: torch.Tensor, points: torch.Tensor, all_stacks: bool = True) -> list[torch.Tensor]:
        """Occupancy predictions of every stack (training) or of the last one only."""
        feats = self.features(images)
        use = feats if all_stacks else feats[-1:]
        return [self.query(f, points) for f in use]


class TurnClassifier(nn.Module):
    """Which way is the drop turned? Strided convolutions over the whole input, so the positions of
    the glare points relative to the silhouette count (a CNN of this shape told the turn from C
    inputs 96 % of the time in experiments/mirror_views.py --probe). (B, C, H, W) -> (B,) logits."""

    def __init__(self, in_channels: int):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(in_channels, 16, 5, 2, 2), nn.ReLU(), nn.Conv2d(16, 32, 3, 2, 1), nn.ReLU(),
                                 nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU(), nn.Conv2d(64, 64, 3, 2, 1), nn.ReLU(),
                                 nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(64, 1))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images)[:, 0]


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
