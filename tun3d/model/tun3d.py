"""The TUN3D network: MinkResNet backbone + TR3D neck + detection head + layout head."""
from __future__ import annotations

import json
import math

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from kernels.sparse import SparseTensor

from .assign import assign_boxes, assign_walls
from .backbone import MinkResNet
from .batch import Batch, collate, label_bounds
from .boxes import decode_boxes
from .configs import ModelConfig, get_config
from .heads import DetectionHead, LayoutHead
from .losses import LossSums, diou_loss, reduce_losses, sigmoid_focal_loss, wall_l1_loss
from .neck import TR3DNeck
from .postprocess import postprocess_detections, postprocess_walls
from .walls import get_wall_param

__all__ = ["TUN3D"]

_FORMAT = "tun3d-checkpoint"
_LEVEL_STRIDES = (16, 32)  # the head levels in input-voxel units (0.16 m, 0.32 m at 1 cm)
_LAYOUT_LEVEL = 1
# build the last forward's coordinate structures before the first conv (TUN3D._network_input);
# False: each when a conv first asks for it (for side-by-side timings, bench.model_speed --no-plan)
BUILD_MAPS_FIRST = True


def _first_rows(keep: torch.Tensor, capacity: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The True rows of ``keep`` (bool [N]) in order, as a list of fixed length ``min(capacity,
    N)`` (``capacity``: a host int no smaller than their count): int64 row indices (the rows past
    the count are 0) and bool, which of them are real. A boolean selection with no wait for the
    device to learn its size."""
    capacity = min(capacity, len(keep))
    slot = torch.where(keep, keep.cumsum(0) - 1, capacity).clamp(max=capacity)
    rows = torch.zeros(capacity + 1, dtype=torch.int64, device=keep.device).scatter_(
        0, slot, torch.arange(len(keep), device=keep.device))[:capacity]
    return rows, torch.arange(capacity, device=keep.device) < keep.sum()


def _masked(keep: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``values`` [N,...] where ``keep`` (bool [N]), else 0. Its gradient is exactly 0 outside
    ``keep``, so non-finite terms of the rows left out (the fill rows of :func:`_first_rows`)
    reach neither the loss nor the gradients when both the inputs and the outputs of a term are
    masked."""
    return torch.where(keep.view(-1, *([1] * (values.dim() - 1))), values, 0.0)


def _scene_rows(batch_index: torch.Tensor, b: int, n_scenes: int):
    """Selects scene ``b``'s rows of tensors indexed like ``batch_index``: a function of such a
    tensor. One read-back (for the count), none for a batch of one scene (all rows)."""
    if n_scenes == 1:
        return lambda t: t
    rows = (batch_index == b).nonzero().squeeze(1)
    return lambda t: t.index_select(0, rows)


class TUN3D(nn.Module):
    """Joint 3D object detection and wall estimation from a point cloud.

    Build with ``TUN3D.from_config(name)`` (see ``tun3d.model.configs.get_config``) or
    ``TUN3D(ModelConfig)``; load with ``TUN3D.from_checkpoint(path)``.

    - ``forward(batch)`` -> training loss dict (``cls_bbox_loss``, ``bbox_loss``,
      ``cls_layout_loss``, ``layout_loss``, ``loss``); ``batch`` is a list of scene dicts, the dict
      made by ``tun3d.data.collate`` or a ``tun3d.model.Batch``. Scenes need ``boxes``, ``labels``
      (indices into their dataset's classes), ``walls``; the dataset is ``scene["dataset"]`` or the
      one whose class list equals ``scene["classes"]``.
    - ``predict(points)`` -> dict for one scene; ``predict_batch(batch)`` -> list of dicts.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        if not isinstance(config, ModelConfig):
            raise TypeError(f"config must be a ModelConfig, got {type(config).__name__}")
        self.config = config
        self._dataset_tables = {}  # (kind, dataset, device) -> tensor, see _dataset_table
        # per mode (training or not), the coordinate structures the last forward built and the
        # layouts its convs derived from them, see _network_input
        self._coord_plans = {True: [], False: []}
        self.wall_param = get_wall_param(config.wall_param)
        self.backbone = MinkResNet(config.in_channels, config.backbone_planes, config.backbone_blocks)
        self.neck = TR3DNeck(config.backbone_planes[1:], config.neck_channels)
        self.det_head = DetectionHead(config.neck_channels, len(config.classes))
        self.layout_head = LayoutHead(
            config.neck_channels, self.wall_param.n_params, config.voxel_size,
            bev=self.wall_param.location_dim == 2, n_convs=config.n_layout_convs,
            n_quantiles=config.n_z_quantiles, z_hidden=config.z_hidden)

    # ---- construction and checkpoints ------------------------------------------------------
    @classmethod
    def from_config(cls, name: str | ModelConfig, **changes) -> "TUN3D":
        """A freshly initialised model of a named config (``changes`` override config fields)."""
        config = name if isinstance(name, ModelConfig) else get_config(name)
        return cls(config.replace(**changes) if changes else config)

    def save(self, path) -> None:
        """One safetensors file: the state dict, and the config as JSON in the metadata."""
        from safetensors.torch import save_file

        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(state, str(path), metadata={"format": _FORMAT,
                                              "config": json.dumps(self.config.to_dict())})

    @classmethod
    def from_checkpoint(cls, path, map_location: str | torch.device = "cpu") -> "TUN3D":
        """Load a file written by :meth:`save` (no pickle)."""
        from safetensors import safe_open
        from safetensors.torch import load_file

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        if meta.get("format") != _FORMAT or "config" not in meta:
            raise ValueError(f"{path} is not a TUN3D checkpoint (no '{_FORMAT}' metadata)")
        model = cls(ModelConfig.from_dict(json.loads(meta["config"])))
        model.load_state_dict(load_file(str(path), device=str(torch.device(map_location))))
        return model.to(map_location)

    # ---- the network -----------------------------------------------------------------------
    def _batch(self, batch) -> Batch:
        if isinstance(batch, Batch):
            return batch
        device = next(self.parameters()).device
        return collate(batch, self.config.voxel_size, self.config.color_mean,
                       reduce="random" if self.training else "first", device=device)

    def prepare(self, batch) -> Batch:
        """``batch`` collated onto the model's device (as ``forward`` would) with its network
        input built (``Batch.network_input``, see :meth:`_network_input`): the part of a step in
        which the host waits for the device. ``training.run`` prepares the next batch on another
        thread and CUDA stream while the current step runs."""
        batch = self._batch(batch)
        batch.network_input = self._network_input(batch, derive=True)  # a prepared batch's own, kept
        return batch

    def _network_input(self, batch: Batch, derive: bool = False) -> SparseTensor:
        """The batch's input tensor, its manager holding every kernel map, downsampling, union and
        BEV projection the last forward in this mode (training or not) built, in that order
        (``CoordinateManager.build_plan``): on CUDA the host waits for the device for the sizes
        of new sets only here, before the first conv. With ``derive`` (:meth:`prepare`, on the
        prepare's thread and stream), also the layouts that forward's convs and its backward
        derived from the maps (pair counts, whose read-back waits for the device, row orders,
        inverted tables), none of them left to the step; else the convs derive them on first use
        (in the step, after the maps: its waits are then short, and the tables are not held
        through the forward). A prepared batch's own input (:meth:`prepare`)."""
        x = batch.network_input
        if x is None:
            x = batch.sparse_tensor()
            if BUILD_MAPS_FIRST:
                x.manager.build_plan(self._coord_plans[self.training], derive)
        # this forward's, completed by what it and its backward build and derive themselves
        self._coord_plans[self.training] = x.manager.plan
        return x

    def _run(self, batch: Batch):
        """Network outputs: per level (locations [N,3] m, batch [N], reg [N,6], cls [N,C]), the
        layout head's (locations [M,D], batch [M], cls [M,1], reg [M,n]) and the head levels
        (SparseTensors)."""
        levels = self.neck(self.backbone(self._network_input(batch)))
        for level, stride in zip(levels, _LEVEL_STRIDES):
            if level.stride != stride:
                raise RuntimeError(f"head level has tensor stride {level.stride}, expected {stride}")
        det = []
        for level in levels:
            reg, cls = self.det_head(level)
            det.append((level.coords[:, 1:].float() * self.config.voxel_size,
                        level.coords[:, 0].long(), reg, cls))
        quantiles = (self.layout_head.scene_quantiles(batch.points)
                     if self.config.n_z_quantiles > 0 else None)
        layout = self.layout_head(levels[_LAYOUT_LEVEL], quantiles)
        return det, layout, levels

    def _dataset_table(self, kind: str, dataset: str, device) -> torch.Tensor:
        """A per-dataset table on ``device``, by ``kind``: "columns" int64 [C_dataset] is
        ``config.class_columns(dataset)``, "levels" int64 [C_dataset] its ``label2level``,
        "weights" float32 [2] its (detection, layout) loss weights times its dataset weight,
        "in_dataset" bool [C] which columns of the union class list are its classes. Made once
        per (kind, dataset, device): each copy of a host list to a GPU waits for the device."""
        key = (kind, dataset, torch.device(device))
        if key not in self._dataset_tables:
            spec = self.config.dataset(dataset)
            if kind == "columns":
                table = torch.tensor(self.config.class_columns(dataset), dtype=torch.int64)
            elif kind == "levels":
                table = torch.tensor(spec.label2level, dtype=torch.int64)
            elif kind == "weights":
                table = torch.tensor([spec.det_weight * spec.dataset_weight,
                                      spec.layout_weight * spec.dataset_weight], dtype=torch.float32)
            elif kind == "in_dataset":
                table = torch.zeros(len(self.config.classes), dtype=torch.bool)
                table[self.config.class_columns(dataset)] = True
            else:
                raise ValueError(f"unknown dataset table {kind!r}")
            self._dataset_tables[key] = table.to(device)
        return self._dataset_tables[key]

    def _scene_det(self, det, b, n_scenes: int, dataset: str):
        """Scene b's detection outputs over both levels: locations, reg, cls (the class columns
        of its ``dataset`` only)."""
        locs, regs, clss = [], [], []
        for loc, batch, reg, cls in det:
            rows = _scene_rows(batch, b, n_scenes)
            locs.append(rows(loc))
            regs.append(rows(reg))
            columns = self._dataset_table("columns", dataset, cls.device)
            clss.append(rows(cls).index_select(1, columns))
        return torch.cat(locs), torch.cat(regs), torch.cat(clss)

    def forward(self, batch) -> dict:
        """Training losses of a batch (see the class docstring and ``tun3d.model.losses``).

        The whole batch is assigned and reduced at once (no per-scene loop) and, on a prepared
        batch (:meth:`prepare`), without a wait for the device: the assignment's padded widths
        come from the levels' rows per scene (which ``prepare`` reads), the positives are
        gathered into lists of a length known on the host (:func:`_first_rows`), and the
        normalisers stay on the device."""
        batch = self._batch(batch)
        det, (wall_loc, wall_batch, wall_cls, wall_reg), levels = self._run(batch)
        device = wall_cls.device
        specs = [self.config.dataset_of(scene) for scene in batch.scenes]
        columns = [self._dataset_table("columns", s.name, device) for s in specs]
        self._check_labels(batch, columns)
        det_w, layout_w = torch.stack([self._dataset_table("weights", s.name, device)
                                       for s in specs]).unbind(1)                  # [B] each
        in_dataset = torch.stack([self._dataset_table("in_dataset", s.name, device) for s in specs])  # [B,C]
        n_classes = det[0][3].shape[1]

        loc, scene, reg, cls = (torch.cat(parts) for parts in zip(*det))
        level = torch.cat([torch.full_like(d[1], i) for i, d in enumerate(det)])
        box_levels = [self._dataset_table("levels", s.name, device)[labels.long()]
                      for s, labels in zip(specs, batch.labels)]
        # the most locations a scene has, from the levels' rows per scene (read by prepare)
        n_scenes = len(specs)
        box_width = max(map(sum, zip(*(lv.batch_counts(n_scenes) for lv in levels))))
        wall_width = max(self.layout_head.rows_per_scene(levels[_LAYOUT_LEVEL], n_scenes))
        assigned = assign_boxes(loc, scene, level, batch.boxes, box_levels, self.config.center_k,
                                box_width)
        pos = assigned >= 0
        # labels as columns of the union class list; index -1 (background) picks the appended n_classes
        targets = torch.cat([c[labels.long()] for c, labels in zip(columns, batch.labels)]
                            + [columns[0].new_full((1,), n_classes)])
        focal = sigmoid_focal_loss(cls, targets[assigned]) * in_dataset[scene]
        # the regression terms of the positives, gathered into a list of fixed length (each
        # object claims at most k locations; the fill rows masked out): no wait for their count
        boxes = F.pad(torch.cat(batch.boxes).to(device), (0, 0, 0, 1), value=1.0)
        rows, real = _first_rows(pos, self.config.center_k * sum(map(len, batch.boxes)))
        pred = decode_boxes(loc[rows], _masked(real, reg.index_select(0, rows).float()))
        diou = _masked(real, diou_loss(pred, boxes[assigned[rows]]))

        w_assigned = assign_walls(wall_loc, wall_batch, batch.walls, self.config.layout_k,
                                  wall_width)
        w_pos = w_assigned >= 0
        # the wall focal loss counts only scenes with wall positives (the reference's rule)
        has_walls = torch.zeros(n_scenes, device=device).index_add_(0, wall_batch, w_pos.float()) > 0
        w_focal = sigmoid_focal_loss(wall_cls, (~w_pos).long()).sum(1)
        walls = F.pad(torch.cat(batch.walls).to(device), (0, 0, 0, 0, 0, 1))
        w_rows, w_real = _first_rows(w_pos, self.config.layout_k * sum(map(len, batch.walls)))
        target = self.wall_param.encode(walls[w_assigned[w_rows]], wall_loc[w_rows])
        raw = _masked(w_real, wall_reg.index_select(0, w_rows).float())
        w_l1 = _masked(w_real, wall_l1_loss(self.wall_param.activate(raw), target))
        sums = LossSums(
            det_cls=(focal.sum(1) * det_w[scene]).sum(), det_pos=pos.sum(),
            det_reg=(diou * det_w[scene[rows]]).sum(),
            layout_cls=(w_focal * (layout_w * has_walls)[wall_batch]).sum(),
            layout_pos=w_pos.sum(), layout_reg=(w_l1 * layout_w[wall_batch[w_rows]]).sum())
        anchor = sum(t.sum() for _, _, r, c in det for t in (r, c)) + wall_cls.sum() + wall_reg.sum()
        return reduce_losses(sums, anchor)

    @staticmethod
    def _check_labels(batch: Batch, columns: list) -> None:
        """Raise ValueError naming the first scene with a label outside its dataset's classes
        (from the host labels' bounds that ``collate`` kept; else one read-back for the batch)."""
        bounds = batch.label_bounds if batch.label_bounds is not None else label_bounds(batch.labels)
        for b, (extremes, cols) in enumerate(zip(bounds, columns)):
            if extremes is not None and (extremes[0] < 0 or extremes[1] >= len(cols)):
                raise ValueError(f"scene {batch.scenes[b].get('name', b)}: labels outside "
                                 f"0..{len(cols) - 1}")

    # ---- inference -------------------------------------------------------------------------
    @torch.no_grad()
    def predict_batch(self, batch) -> list:
        """Predictions for every scene of a batch (list of scene dicts, ``tun3d.data.collate``
        output or ``Batch``), in eval mode. Returns one dict per scene, see :meth:`predict`."""
        was_training = self.training
        # a mode switch sets every submodule (1.5 ms of host time for scannet's): only when needed
        switch = any(m.training for m in self.modules())
        if switch:
            self.eval()
        try:
            batch = self._batch(batch)
            det, (wall_loc, wall_batch, wall_cls, wall_reg), _ = self._run(batch)
            out = []
            n_scenes = len(batch.scenes)
            for b, scene in enumerate(batch.scenes):
                spec = self.config.dataset_of(scene)
                loc, reg, cls = self._scene_det(det, b, n_scenes, spec.name)
                boxes, scores, labels = postprocess_detections(loc, reg, cls, self.config.test)
                rows = _scene_rows(wall_batch, b, n_scenes)
                walls, wall_scores = postprocess_walls(rows(wall_loc), rows(wall_reg), rows(wall_cls),
                                                       self.wall_param, self.config.test)
                out.append({"boxes": boxes, "scores": scores, "labels": labels, "walls": walls,
                            "wall_scores": wall_scores, "class_names": spec.classes})
            return out
        finally:
            if switch:
                self.train(was_training)

    def predict(self, points, dataset: str | None = None) -> dict:
        """Detect objects and walls in one point cloud.

        Args:
            points: [N,6] xyzrgb (torch tensor or numpy), metres, z up, floor at z=0. Colours in
                0-255, or in 0-1: if no colour value exceeds 1.0 the colours are taken as 0-1 and
                scaled by 255 (a 0-255 cloud whose colours are all <= 1 is therefore misread).
            dataset: which of the config's datasets' class lists to use (default: the first).
        Returns:
            dict of float32 ``boxes`` [K,6] (cx,cy,cz,dx,dy,dz), ``scores`` [K], int64 ``labels`` [K]
            (indices into ``class_names``), ``walls`` [W,4,3] ``[a_bottom, b_bottom, a_top, b_top]``,
            ``wall_scores`` [W], and ``class_names``; tensors on the model's device, by score.
        """
        pts = torch.as_tensor(np.asarray(points) if not isinstance(points, torch.Tensor) else points)
        if pts.dim() != 2 or pts.shape[1] != 6:
            raise ValueError(f"points must be [N,6] xyzrgb, got shape {tuple(pts.shape)}")
        if pts.shape[0] == 0:
            raise ValueError("points is empty")
        pts = pts.float()
        # one read-back: NaN and infinities reach the extremes (a sixth of an isfinite pass here)
        lo, hi, colour_max = torch.stack([*torch.aminmax(pts), pts[:, 3:].max()]).tolist()
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError("points contains NaN or infinite values")
        if colour_max <= 1.0:
            pts = torch.cat([pts[:, :3], pts[:, 3:] * 255.0], dim=1)
        name = dataset if dataset is not None else self.config.datasets[0].name
        self.config.dataset(name)
        return self.predict_batch([{"name": "input", "points": pts, "dataset": name}])[0]
