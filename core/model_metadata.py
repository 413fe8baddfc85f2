"""The ONNX model's self-description: one JSON document in ``metadata_props['qnav']``, schema version 1.

Fields (all required unless marked optional)::

    schema                 1
    state_layout_version   runtime.state.STATE_LAYOUT_VERSION
    state_dim              24
    input / outputs        "state" [N, 24] float32 raw px → "q" [N, 8] float32, "action" [N] int64
    actions                the action table [[0, 1], [0, -1], ...] (paper order)
    b_px                   B: px moved per action unit
    px_to_m                metres per px of the LOCAL_NED transform
    map_name, map_hash     the map the model was trained on (content hash, sha256 hex)
    obstacle_slots         6; pad_point [x, y]; d_max (px); goal_radius (px)
    architecture           network description (dueling, hidden sizes, input features); ``n_balls``
                           and ``ball_counts``: the ball counts of the training episodes
    train_config_hash      hash of the TrainConfig; seed
    eval                   the model card's evaluation results (optional: {} if none)
    distillation           a distilled model's teacher (file sha256, config hash, layers) and its argmax
                           agreement with it (optional: {} for a model trained by `qnav train`)
    fallback               a distilled model's teacher as its fallback (core/fallback.py): ``file`` (an ONNX
                           model in the same folder), its ``sha256`` and ``min_gap_q`` (optional: {} for none)
    qnav_version           version of qnav that exported it

:func:`check_fits` is what the runtime calls before it drives anything.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

from qnav.core import state as S
from qnav.core.errors import QnavError

METADATA_KEY = "qnav"
METADATA_SCHEMA = 1
INPUT_NAME = "state"
Q_OUTPUT = "q"
ACTION_OUTPUT = "action"


class ModelMetadataError(QnavError):
    """An ONNX model whose qnav metadata is missing, of an unknown version, or does not fit."""


@dataclass(frozen=True)
class ModelMetadata:
    schema: int
    state_layout_version: int
    state_dim: int
    actions: list[list[float]]
    b_px: float
    px_to_m: float
    map_name: str
    map_hash: str
    obstacle_slots: int
    pad_point: list[float]
    d_max: float
    goal_radius: float
    architecture: dict[str, Any]
    train_config_hash: str
    seed: int
    qnav_version: str
    eval: dict[str, Any] = field(default_factory=dict)
    distillation: dict[str, Any] = field(default_factory=dict)
    fallback: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str, source: str = "model") -> ModelMetadata:
        try:
            data = json.loads(text)
        except json.JSONDecodeError:
            raise ModelMetadataError(f"{source}: qnav metadata is not valid JSON") from None
        if not isinstance(data, dict):
            raise ModelMetadataError(f"{source}: qnav metadata must be a JSON object")
        if data.get("schema") != METADATA_SCHEMA:
            raise ModelMetadataError(
                f"{source}: unknown qnav metadata schema {data.get('schema')!r} (this runtime reads {METADATA_SCHEMA})"
            )
        names = set(cls.__dataclass_fields__)
        required = names - {"eval", "distillation", "fallback"}
        missing = sorted(required - set(data))
        if missing:
            raise ModelMetadataError(f"{source}: qnav metadata lacks field(s): {', '.join(missing)}")
        meta = cls(**{k: data[k] for k in names if k in data})
        meta.check_layout(source)
        meta.check_fallback(source)
        return meta

    def check_fallback(self, source: str = "model") -> None:
        """A fallback names a file beside the model, its sha256 and a gap ≥ 0."""
        fb = self.fallback
        if not fb:
            return
        gap = fb.get("min_gap_q")
        ok = (isinstance(fb, dict) and isinstance(fb.get("file"), str) and fb["file"]
              and "/" not in fb["file"] and "\\" not in fb["file"]
              and isinstance(fb.get("sha256"), str) and len(fb["sha256"]) == 64
              and isinstance(gap, int | float) and math.isfinite(gap) and gap >= 0)
        if not ok:
            raise ModelMetadataError(f"{source}: qnav metadata's fallback must name a file beside the model, "
                                     "its sha256 and min_gap_q ≥ 0")

    @property
    def trained_ball_counts(self) -> list[int]:
        """Ball counts the model saw in training (a model from before ``ball_counts``: its one n_balls)."""
        counts = self.architecture.get("ball_counts")
        if isinstance(counts, list) and counts:
            return [int(c) for c in counts]
        return [int(self.architecture.get("n_balls", 4))]

    @property
    def max_trained_balls(self) -> int:
        """The most balls any training episode had: a world with more is input the model never saw."""
        return max(self.trained_ball_counts)

    def check_layout(self, source: str = "model") -> None:
        """The state layout this runtime builds must be the one the model was trained on."""
        if self.state_layout_version != S.STATE_LAYOUT_VERSION or self.state_dim != S.STATE_DIM:
            raise ModelMetadataError(
                f"{source}: model expects state layout v{self.state_layout_version} ({self.state_dim} values), "
                f"this runtime builds v{S.STATE_LAYOUT_VERSION} ({S.STATE_DIM})"
            )
        if self.obstacle_slots != S.N_OBSTACLE_SLOTS or list(self.pad_point) != list(S.PAD_POINT):
            raise ModelMetadataError(f"{source}: model's obstacle slots/padding differ from this runtime's")
        if len(self.actions) != 8:
            raise ModelMetadataError(f"{source}: model must have 8 actions, has {len(self.actions)}")

    def check_fits(
        self,
        map_hash: str | None = None,
        px_to_m: float | None = None,
        source: str = "model",
        map_name: str | None = None,
    ) -> None:
        """Refuse a model trained for another map or frame scale.

        ``map_hash`` is the vehicle's map content hash or a prefix of it; ``map_name`` (optional) only
        labels it in the error.
        """
        if map_hash is not None and not (map_hash == self.map_hash or self.map_hash.startswith(map_hash)
                                         or map_hash.startswith(self.map_hash)):
            theirs = f"{map_name!r} ({map_hash[:16]})" if map_name else map_hash[:16]
            raise ModelMetadataError(
                f"{source}: model was trained on map {self.map_name!r} ({self.map_hash[:16]}), "
                f"the vehicle's map is {theirs}"
            )
        if px_to_m is not None and abs(px_to_m - self.px_to_m) > 1e-12:
            raise ModelMetadataError(f"{source}: model uses {self.px_to_m} m/px, the vehicle {px_to_m} m/px")
