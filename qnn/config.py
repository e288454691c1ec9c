"""Configs of the quasistatic network: frozen dataclasses built from dicts.

Unknown keys are errors that name the key (nanoGPT-style configs, STYLE §11),
so a typo in a config file never silently falls back to a default.

>>> CNNConfig.from_dict({"base_resolution": 8}).resolution
64
"""
from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field

#: bumped when the checkpoint layout changes; a newer checkpoint is refused.
CHECKPOINT_FORMAT = 1
CODE_VERSION = f"fleshforge-qnn/{CHECKPOINT_FORMAT}"


class ConfigError(ValueError):
    """A config dict that cannot be used; the message names the key and the fix."""


def _coerce(cls, d: dict):
    if not isinstance(d, dict):
        raise ConfigError(f"{cls.__name__} needs a dict, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown key '{unknown[0]}' (known keys: {', '.join(names)})")
    kw = {}
    for k, v in d.items():
        t = hints[k]
        if t is bool:
            ok = isinstance(v, bool)
        elif t is int:
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif t is float:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            v = float(v) if ok else v
        elif t is str:
            ok = isinstance(v, str)
        else:  # tuples
            ok = isinstance(v, (list, tuple))
            v = tuple(v) if ok else v
        if not ok:
            raise ConfigError(f"{cls.__name__}.{k} must be {getattr(t, '__name__', t)}, got {v!r}")
        kw[k] = v
    obj = cls(**kw)
    for ok, msg in obj._validate():
        if not ok:
            raise ConfigError(f"{cls.__name__}: {msg}")
    return obj


class _FromDict:
    @classmethod
    def from_dict(cls, d: dict):
        """Build from a dict; unknown keys and wrong types raise ``ConfigError``."""
        return _coerce(cls, d)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class CNNConfig(_FromDict):
    """Pixel decoder of Jin et al. 2020 (NOTES §3).

    A ``base_channels`` x ``base_resolution``² feature map is upsampled by
    ``blocks`` transposed convolutions, halving channels each time; the defaults
    give 64x16x16 -> 8x128x128. ``base_resolution = 8`` gives a 64 px image.
    """
    hidden: int = 128
    base_channels: int = 64
    base_resolution: int = 16
    blocks: int = 3

    def _validate(self):
        yield self.hidden >= 1, "hidden must be >= 1"
        yield self.blocks >= 1, "blocks must be >= 1"
        yield self.base_resolution >= 2, "base_resolution must be >= 2"
        yield self.base_channels >= 2 ** self.blocks, \
            f"base_channels must be >= 2**blocks = {2 ** self.blocks} (channels halve per block)"

    @property
    def resolution(self) -> int:
        """Side of the output UV image in pixels."""
        return self.base_resolution * 2 ** self.blocks


@dataclass(frozen=True)
class PCAMLPConfig(_FromDict):
    """PCA basis of the training displacements (``components`` modes) and an
    MLP from joint rotations to the mode coefficients (the paper's simpler
    alternative)."""
    components: int = 32
    hidden: tuple = (256, 256)

    def _validate(self):
        yield self.components >= 1, "components must be >= 1"
        yield len(self.hidden) >= 1 and all(isinstance(h, int) and h >= 1 for h in self.hidden), \
            "hidden must be a non-empty list of positive layer widths"


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity: a worker's share, not the machine's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:                       # no sched_getaffinity (macOS, Windows)
        return os.cpu_count() or 1


@dataclass(frozen=True)
class TrainConfig(_FromDict):
    """Optimisation: Adam at ``lr`` on the L2 loss of normalised local
    displacements, split by pose ``fractions`` (train, val, test), early stop
    after ``patience`` epochs without validation improvement or after
    ``max_seconds`` of training (0 = no limit). ``joints``: the
    bones whose rotations feed the network (empty = the dataset's ``joints``
    attribute, else every bone). ``threads``: torch threads, by default every core this
    process may run on (``available_cores``). ``sobolev_weight``: weight of the derivative
    term (the network's derivatives along the sampled angles against the dataset's
    ``dd_local``, normalised like the outputs; 0 = values only); ``sobolev_directions``:
    random unit directions per pose and batch (0 = every sampled angle, the full Jacobian)."""
    seed: int = 0
    lr: float = 1e-3
    batch_size: int = 64
    max_epochs: int = 200
    patience: int = 20
    fractions: tuple = (0.8, 0.1, 0.1)
    weight_decay: float = 0.0
    threads: int = field(default_factory=lambda: available_cores())
    progress: bool = True
    joints: tuple = ()
    max_seconds: float = 0.0
    sobolev_weight: float = 0.0
    sobolev_directions: int = 2

    def _validate(self):
        yield self.lr > 0, "lr must be > 0"
        yield self.batch_size >= 2, "batch_size must be >= 2 (BatchNorm needs two samples)"
        yield self.max_epochs >= 1, "max_epochs must be >= 1"
        yield self.patience >= 1, "patience must be >= 1"
        yield len(self.fractions) == 3 and all(f > 0 for f in self.fractions) \
            and abs(sum(self.fractions) - 1.0) < 1e-9, "fractions must be three positive numbers summing to 1"
        yield self.weight_decay >= 0, "weight_decay must be >= 0"
        yield isinstance(self.threads, int) and self.threads >= 1, \
            f"threads must be an int >= 1 (default: the {available_cores()} cores this process may use)"
        yield all(isinstance(j, str) for j in self.joints), "joints must be a list of bone names"
        yield self.max_seconds >= 0, "max_seconds must be >= 0 (0 = no limit)"
        yield self.sobolev_weight >= 0, "sobolev_weight must be >= 0 (0 = no derivative term)"
        yield self.sobolev_directions >= 0, "sobolev_directions must be >= 0 (0 = the full Jacobian)"
