"""Per-dataset model configurations (classes, label2level, loss weights, test settings).

The named configs follow the authors' released configs (``recognition/configs/tun3d_1xb16_*.py``).
A config is plain data: ``ModelConfig.to_dict()`` is JSON-serialisable and ``ModelConfig.from_dict``
rebuilds it, which is how a checkpoint stores it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

__all__ = ["DatasetSpec", "InferenceConfig", "ModelConfig", "get_config", "CONFIG_NAMES",
           "SCANNET_CLASSES", "S3DIS_CLASSES", "STRUCTURED3D_CLASSES"]

SCANNET_CLASSES = ("cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
                   "picture", "counter", "desk", "curtain", "refrigerator", "showercurtrain",
                   "toilet", "sink", "bathtub", "garbagebin")
S3DIS_CLASSES = ("table", "chair", "sofa", "bookcase", "board")
STRUCTURED3D_CLASSES = ("door", "window")

# head level of every class: 0 = 0.16 m, 1 = 0.32 m (large objects)
SCANNET_LABEL2LEVEL = (0, 1, 0, 1, 1, 0, 1, 1, 0, 1, 1, 1, 0, 0, 0, 0, 1, 0)
S3DIS_LABEL2LEVEL = (1, 0, 1, 1, 0)
STRUCTURED3D_LABEL2LEVEL = (0, 0)


@dataclass(frozen=True)
class DatasetSpec:
    """One training/eval dataset of a model: its class list and how its samples are weighted.

    ``det_weight`` / ``layout_weight`` multiply the detection / layout losses of its samples
    (TUN3D's ``loss_weights``), ``dataset_weight`` both (TUN3D's ``datasets_weights``).
    """
    name: str
    classes: tuple
    label2level: tuple
    det_weight: float = 1.0
    layout_weight: float = 0.25
    dataset_weight: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "classes", tuple(self.classes))
        object.__setattr__(self, "label2level", tuple(int(v) for v in self.label2level))
        if len(self.classes) != len(self.label2level):
            raise ValueError(f"dataset {self.name!r}: {len(self.classes)} classes but "
                             f"{len(self.label2level)} label2level entries")
        if len(set(self.classes)) != len(self.classes):
            raise ValueError(f"dataset {self.name!r}: duplicate class names")


@dataclass(frozen=True)
class InferenceConfig:
    """Inference settings (TUN3D ``test_cfg``).

    Detection: sigmoid, top ``nms_pre`` locations by max class score, per class ``score_thr`` and
    axis-aligned BEV NMS at ``iou_thr``. Walls: sigmoid, top ``nms_pre_layout``, ``score_thr_layout``
    (``score_thr_long_wall`` for walls of ``long_wall`` metres or more, when that is > 0; ours),
    corner NMS at ``nms_radius`` metres; with ``wall_merge``, each kept wall becomes the
    score-weighted mean of the walls it suppressed and itself (ours, not the authors': on synthetic
    validation rooms it raised layout F1 by ~5 points); if ``iou_thr_layout`` is set, a second NMS
    on the walls' axis-aligned boxes (thickened to ``wall_box_thickness`` m) with 3D IoU
    (Structured3D). With ``drop_contained``, walls that are pieces of a higher-scored wall go
    (ours). The synthetic configs keep walls above 0.7, not 0.5, walls of 4 m or more above 0.5, and
    drop the pieces: chosen with the demo model on 60 validation rooms (seeds from 2,000,000),
    layout F1 84.2 at 0.5, 86.7 at 0.7, 87.3 without the pieces (6 fewer FPs, the same TPs), 87.5
    with the long walls' threshold (the model scores long walls lower: 2 more TPs, both over 7 m).
    """
    nms_pre: int = 1000
    score_thr: float = 0.01
    iou_thr: float = 0.5
    nms_pre_layout: int = 70
    score_thr_layout: float = 0.5
    long_wall: float = 0.0
    score_thr_long_wall: float = 0.5
    nms_radius: float = 0.75
    iou_thr_layout: float | None = None
    wall_box_thickness: float = 0.1
    wall_merge: bool = False
    drop_contained: bool = False


@dataclass(frozen=True)
class ModelConfig:
    """Everything that defines a TUN3D network and its training targets.

    Lengths are metres. ``voxel_size`` is the input voxel; the head levels are 16x and 32x it.
    ``color_mean``: input features are ``(rgb - color_mean) / 255`` with rgb in 0-255 (0 for
    ScanNet/S3DIS, 127.5 for Structured3D). ``z_hidden`` is the width of the z-quantile code
    (32 in the released code; the paper's text says 40). ``n_z_quantiles = 0`` drops the code.
    ``wall_param`` is one of ``tun3d.model.walls.WALL_PARAMETERIZATIONS`` ("bev" = the paper's
    2x2D offsets + height; the others are the paper's ablation variants).
    """
    name: str
    datasets: tuple
    voxel_size: float = 0.01
    in_channels: int = 3
    color_mean: float = 0.0
    backbone_planes: tuple = (64, 128, 128, 128)
    backbone_blocks: tuple = (3, 4, 6, 3)
    neck_channels: int = 128
    n_layout_convs: int = 3
    n_z_quantiles: int = 10
    z_hidden: int = 32
    wall_param: str = "bev"
    center_k: int = 6
    layout_k: int = 6
    test: InferenceConfig = field(default_factory=InferenceConfig)

    def __post_init__(self):
        datasets = tuple(d if isinstance(d, DatasetSpec) else DatasetSpec(**d) for d in self.datasets)
        if not datasets:
            raise ValueError("a config needs at least one dataset")
        if len({d.name for d in datasets}) != len(datasets):
            raise ValueError("dataset names must be unique")
        object.__setattr__(self, "datasets", datasets)
        object.__setattr__(self, "backbone_planes", tuple(self.backbone_planes))
        object.__setattr__(self, "backbone_blocks", tuple(self.backbone_blocks))
        if isinstance(self.test, dict):
            object.__setattr__(self, "test", InferenceConfig(**self.test))
        if len(self.backbone_planes) != 4 or len(self.backbone_blocks) != 4:
            raise ValueError("backbone_planes and backbone_blocks need 4 entries (4 stages)")
        if self.voxel_size <= 0:
            raise ValueError(f"voxel_size must be > 0, got {self.voxel_size}")
        if self.n_z_quantiles < 0:
            raise ValueError(f"n_z_quantiles must be >= 0, got {self.n_z_quantiles}")

    # ---- classes ---------------------------------------------------------------------------
    @property
    def classes(self) -> tuple:
        """The class union over all datasets, sorted by name (the columns of the cls layer)."""
        return tuple(sorted({c for d in self.datasets for c in d.classes}))

    def dataset(self, name: str) -> DatasetSpec:
        for d in self.datasets:
            if d.name == name:
                return d
        raise KeyError(f"config {self.name!r} has no dataset {name!r}; "
                       f"it has {[d.name for d in self.datasets]}")

    def class_columns(self, name: str) -> list:
        """Indices into ``classes`` of dataset ``name``'s classes, in that dataset's order."""
        union = self.classes
        return [union.index(c) for c in self.dataset(name).classes]

    def dataset_of(self, scene: dict) -> DatasetSpec:
        """The dataset of a scene dict: its ``"dataset"`` key if present, else the dataset whose
        class list equals ``scene["classes"]`` (the only one, or the first when several match)."""
        if "dataset" in scene:
            return self.dataset(scene["dataset"])
        classes = tuple(scene.get("classes", ()))
        for d in self.datasets:
            if d.classes == classes:
                return d
        if len(self.datasets) == 1 and not classes:
            return self.datasets[0]
        raise ValueError(f"scene {scene.get('name', '?')!r}: its classes {classes} match no dataset "
                         f"of config {self.name!r}; set scene['dataset'] to one of "
                         f"{[d.name for d in self.datasets]}")

    # ---- serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        data = dict(data)
        data["datasets"] = tuple(DatasetSpec(**d) for d in data["datasets"])
        data["test"] = InferenceConfig(**data.get("test", {}))
        return cls(**data)

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)


def _scannet(**kw):
    return DatasetSpec("scannet", SCANNET_CLASSES, SCANNET_LABEL2LEVEL, 1.0, 0.25, **kw)


def _s3dis(**kw):
    return DatasetSpec("s3dis", S3DIS_CLASSES, S3DIS_LABEL2LEVEL, 1.0, 0.2, **kw)


def get_config(name: str) -> ModelConfig:
    """A named config: "scannet", "s3dis", "scannet_s3dis" (the paper's main model, 20 classes),
    "structured3d", "synthetic" (ScanNet-18 classes, ScanNet settings) or "synthetic_small"
    (a small, fast variant for CPU tests: 2 cm voxels, one block per stage, 32/64/64/64 planes)."""
    if name == "scannet":
        return ModelConfig("scannet", (_scannet(),))
    if name == "s3dis":
        return ModelConfig("s3dis", (_s3dis(),))
    if name == "scannet_s3dis":
        return ModelConfig("scannet_s3dis", (_scannet(), _s3dis()))
    if name == "structured3d":
        return ModelConfig(
            "structured3d",
            (DatasetSpec("structured3d", STRUCTURED3D_CLASSES, STRUCTURED3D_LABEL2LEVEL, 0.75, 0.25),),
            color_mean=127.5,
            test=InferenceConfig(nms_pre=1000, score_thr=0.35, iou_thr=0.15, nms_pre_layout=150,
                            score_thr_layout=0.5, nms_radius=0.1, iou_thr_layout=0.1))
    if name == "synthetic":
        return ModelConfig("synthetic", (DatasetSpec("synthetic", SCANNET_CLASSES, SCANNET_LABEL2LEVEL,
                                                     1.0, 0.25),),
                           test=InferenceConfig(score_thr_layout=0.7, long_wall=4.0,
                                                score_thr_long_wall=0.5, wall_merge=True,
                                                drop_contained=True))
    if name == "synthetic_small":
        return get_config("synthetic").replace(
            name="synthetic_small", voxel_size=0.02, backbone_planes=(32, 64, 64, 64),
            backbone_blocks=(1, 1, 1, 1), neck_channels=64)
    raise ValueError(f"unknown config {name!r}; choose one of {CONFIG_NAMES}")


CONFIG_NAMES = ("scannet", "s3dis", "scannet_s3dis", "structured3d", "synthetic", "synthetic_small")
