"""What a benchmark declares about its data: action space, chunking, raw-to-LeRobot key mapping.

These typed specs are the one place where a benchmark's conventions live (LIBERO: delta EEF, H=10, no state;
VLABench: absolute EEF with state; real robots: absolute joints, H=30). Conversion, the QA gate, statistics,
the chunk sampler and (later) the model and the safety layer all read them, so a dataset can never be
interpreted two ways.

Paper symbols: H = ``action_horizon`` (fine chunk), H_ref = ``ref_horizon`` (coarse reference trajectory of the
EAR), s = ``ref_stride``; the coarse chunk is a[t : t + (H_ref - 1) * s + 1 : s].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

# LeRobot feature names used across the project.
ACTION = "action"
STATE = "observation.state"
ENV_STATE = "observation.environment_state"  # privileged simulator state: a training target, never an input
IMAGE_PREFIX = "observation.images."

ActionKind = Literal["delta_eef", "absolute_eef", "absolute_joint"]
GripperEncoding = Literal["pm1", "binary01", "width"]
ImageFix = Literal["none", "rotate180", "flip_vertical"]

_ACTION_KINDS = ("delta_eef", "absolute_eef", "absolute_joint")
_GRIPPER_ENCODINGS = ("pm1", "binary01", "width")
_IMAGE_FIXES = ("none", "rotate180", "flip_vertical")


def _one_of(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not supported; choose one of {', '.join(allowed)}")


@dataclass(frozen=True)
class ActionSpace:
    """The declared action space. ``low``/``high`` are per-dimension bounds the data must respect.

    For ``delta_eef`` they bound the per-step deltas (robosuite OSC_POSE: [-1, 1]); for ``absolute_joint``
    they are the joint limits. The gripper dimension is checked against ``gripper_encoding`` instead.
    """

    kind: ActionKind = "delta_eef"
    dim: int = 7
    low: tuple[float, ...] = (-1.0,) * 7
    high: tuple[float, ...] = (1.0,) * 7
    gripper_index: int | None = 6
    gripper_encoding: GripperEncoding = "pm1"
    gripper_width_max: float | None = None  # metres (or the dataset's unit) for encoding "width"

    def __post_init__(self):
        _one_of("action_space.kind", self.kind, _ACTION_KINDS)
        _one_of("action_space.gripper_encoding", self.gripper_encoding, _GRIPPER_ENCODINGS)
        if self.dim <= 0:
            raise ValueError(f"action_space.dim must be positive, got {self.dim}")
        object.__setattr__(self, "low", tuple(float(x) for x in self.low))
        object.__setattr__(self, "high", tuple(float(x) for x in self.high))
        if len(self.low) != self.dim or len(self.high) != self.dim:
            raise ValueError(
                f"action_space.low/high need {self.dim} entries (one per action dimension), "
                f"got {len(self.low)} and {len(self.high)}"
            )
        bad = [i for i, (lo, hi) in enumerate(zip(self.low, self.high)) if not lo < hi]
        if bad:
            raise ValueError(f"action_space.low must be < high in every dimension; violated at {bad}")
        if self.gripper_index is not None and not 0 <= self.gripper_index < self.dim:
            raise ValueError(
                f"action_space.gripper_index={self.gripper_index} is outside [0, {self.dim}); "
                "use null for an action space without a gripper"
            )
        if self.gripper_encoding == "width" and (
            self.gripper_width_max is None or self.gripper_width_max <= 0
        ):
            raise ValueError("action_space.gripper_encoding='width' needs a positive gripper_width_max")

    @property
    def gripper_values(self) -> tuple[float, float] | None:
        """(open, closed) for the discrete encodings; None for a continuous width."""
        return {"pm1": (-1.0, 1.0), "binary01": (0.0, 1.0), "width": None}[self.gripper_encoding]


@dataclass(frozen=True)
class ChunkSpec:
    """Action chunking: fine chunk a[t:t+H] and coarse chunk a[t : t+(H_ref-1)*s+1 : s]."""

    action_horizon: int = 10  # H
    ref_horizon: int = 15  # H_ref
    ref_stride: int = 2  # s

    def __post_init__(self):
        for name in ("action_horizon", "ref_horizon", "ref_stride"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"chunk.{name} must be a positive integer, got {value!r}")

    @property
    def ref_span(self) -> int:
        """Number of future frames the coarse chunk covers (inclusive of frame t)."""
        return (self.ref_horizon - 1) * self.ref_stride + 1

    @property
    def fine_offsets(self) -> tuple[int, ...]:
        return tuple(range(self.action_horizon))

    @property
    def coarse_offsets(self) -> tuple[int, ...]:
        return tuple(range(0, self.ref_span, self.ref_stride))


@dataclass(frozen=True)
class FeatureMap:
    """How a raw (robomimic/LIBERO HDF5) demo maps to LeRobot features.

    ``cameras`` maps raw obs keys to camera names (``front`` -> ``observation.images.front``); ``state_keys``
    are raw obs keys concatenated in order into ``observation.state`` (empty: the benchmark has no state).
    ``env_state_keys`` are concatenated into ``observation.environment_state`` (LeRobot's name for the scene's
    state), zero-padded to ``env_state_dim`` so tasks with different objects share one feature; the model only
    ever trains on it (``model.conditioning``), so a dataset without it serves every policy.
    """

    cameras: dict[str, str] = field(
        default_factory=lambda: {"agentview_rgb": "front", "eye_in_hand_rgb": "wrist"}
    )
    state_keys: tuple[str, ...] = ("ee_pos", "ee_ori", "gripper_states")
    image_fix: ImageFix = "rotate180"
    task_attr: str | None = None  # data.attrs key holding the instruction; None: problem_info JSON
    env_state_keys: tuple[str, ...] = ()
    env_state_dim: int | None = None  # width after zero padding; needed with env_state_keys

    def __post_init__(self):
        _one_of("features.image_fix", self.image_fix, _IMAGE_FIXES)
        object.__setattr__(self, "env_state_keys", tuple(self.env_state_keys))
        if self.env_state_keys and (not isinstance(self.env_state_dim, int) or self.env_state_dim < 1):
            raise ValueError(
                f"features.env_state_keys={list(self.env_state_keys)} needs features.env_state_dim, the padded "
                f"width of observation.environment_state (the widest task's concatenation), got {self.env_state_dim!r}"
            )
        if not self.cameras:
            raise ValueError("features.cameras is empty: map at least one raw image key to a camera name")
        object.__setattr__(self, "cameras", dict(self.cameras))
        object.__setattr__(self, "state_keys", tuple(self.state_keys))
        names = list(self.cameras.values())
        if len(set(names)) != len(names):
            raise ValueError(f"features.cameras maps two raw keys to the same camera name: {names}")

    @property
    def image_features(self) -> tuple[str, ...]:
        """The cameras the dataset stores."""
        return tuple(IMAGE_PREFIX + name for name in self.cameras.values())


@dataclass(frozen=True)
class QAThresholds:
    """Tolerances of the dataset QA gate (``acot validate``)."""

    fps_tolerance: float = 1e-3  # seconds of allowed deviation from 1/fps between frames
    outlier_z: float = 8.0  # robust z-score (median/MAD) above which an action value is an outlier
    outlier_fraction_error: float = 0.01  # more outliers than this fraction of a dimension's frames -> error
    idle_motion_eps: float = 1e-3  # an action/state step smaller than this is "static"
    idle_tail_frames: int = 20  # a static tail at least this long is reported
    paraphrase_similarity: float = 0.85  # distinct task texts more similar than this are flagged

    def __post_init__(self):
        for name in ("fps_tolerance", "outlier_z", "idle_motion_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"qa.{name} must be positive")
        if not 0 < self.paraphrase_similarity <= 1:
            raise ValueError("qa.paraphrase_similarity must be in (0, 1]")
        if self.idle_tail_frames < 1:
            raise ValueError("qa.idle_tail_frames must be >= 1")


@dataclass(frozen=True)
class DatasetSpec:
    """Everything a benchmark declares about its demonstrations."""

    name: str
    fps: int = 20
    action_space: ActionSpace = field(default_factory=ActionSpace)
    chunk: ChunkSpec = field(default_factory=ChunkSpec)
    features: FeatureMap = field(default_factory=FeatureMap)
    image_size: tuple[int, int] = (128, 128)  # (h, w) stored in the LeRobot dataset
    use_state: bool = False  # whether the policy is fed observation.state (LIBERO: no)
    trim_idle_tail: bool = False  # conversion drops static tails longer than qa.idle_tail_frames
    qa: QAThresholds = field(default_factory=QAThresholds)

    def __post_init__(self):
        if not self.name:
            raise ValueError("benchmark name must be non-empty")
        if not isinstance(self.fps, int) or self.fps <= 0:
            raise ValueError(f"fps must be a positive integer, got {self.fps!r}")
        h, w = self.image_size
        if h <= 0 or w <= 0:
            raise ValueError(f"image_size must be positive (h, w), got {self.image_size}")
        object.__setattr__(self, "image_size", (int(h), int(w)))

    @property
    def min_episode_length(self) -> int:
        """An episode shorter than the fine chunk cannot give a single unpadded training target."""
        return self.chunk.action_horizon
