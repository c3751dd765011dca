"""The ``Forecaster`` protocol, the registry of installed forecasters, and safe checkpoints.

Protocol (``docs/evaluation.md``). A forecaster has

- ``name: str`` — its registry name (``"last-frame"``, ``"lopr"``, ...);
- ``stochastic: bool`` — whether ``predict`` draws samples (deterministic models return K = 1);
- ``inputs: tuple[str, ...]`` — the past-frame modalities it reads, a subset of
  ``("ogm", "camera", "map", "ego_pose", "past_boxes")`` that includes ``"ogm"``; the window
  dataset reads camera, map, ego pose and past boxes only when asked (``past_boxes`` marks a
  perception oracle: the ground-truth boxes of the past frames, see ``ogmbench.models.windows``);
- ``predict(batch, horizon, num_samples) -> torch.Tensor`` — ``batch`` is a dict of past frames
  only: ``ogm`` <torch.float32: B, P, H, W> probabilities, ``timestamp_us`` <torch.int64: B, P>,
  and, when in ``inputs``, ``camera`` <torch.uint8: B, P, n_cam, 3, H, W>, ``map``
  <torch.uint8: B, P, n_layers, H, W> and ``ego_pose`` <torch.float32: B, P, 3>: (x, y, yaw) of
  each past ego pose in the frame of the last past ego pose (x forward, y left, metres; yaw in
  radians, counter-clockwise; row P-1 is (0, 0, 0)), ``past_boxes`` <torch.float32: B, P, N, 5>
  and ``past_box_instance`` <torch.int64: B, P, N>. No future pose, frame, box or timestamp is ever
  in ``batch``; future frames are 100 ms apart (within the gap tolerance). It returns <torch.float32: B, K, horizon, H, W> occupancy
  probabilities in [0, 1], K = ``num_samples`` if stochastic else 1.

Optional: ``num_parameters`` (int) for models that are not ``torch.nn.Module`` (a module's
parameters are counted), ``load_state_dict`` for models with weights, and a ``grid`` keyword in
the constructor, which the evaluator fills with the store's ``GridSpec``.

Registry: forecasters are found by name through the ``ogmbench.forecasters`` entry-point group,
so a package plugs one in with ``pip install`` and no change here (timm-style: one factory,
:func:`create_forecaster`, configs as plain keyword data). The core never imports ``baselines``,
``lopr`` or ``cli``.

Checkpoints: safetensors files (weights) whose metadata holds the model name, the GridSpec and
the constructor config as JSON; ``.pt``/``.ckpt`` files are read with
``torch.load(weights_only=True)``, so loading never unpickles arbitrary objects. Loading checks
the model name and grid and returns the file's SHA-256, which results record.
"""
from __future__ import annotations

import hashlib
import inspect
import json
import math
from dataclasses import dataclass, field
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch

from ogmbench.errors import OgmbenchError
from ogmbench.grid import GridSpec

ENTRY_POINT_GROUP = "ogmbench.forecasters"
CHECKPOINT_FORMAT = 1
MODALITIES = ("ogm", "camera", "map", "ego_pose", "past_boxes")


class ForecasterError(OgmbenchError, ValueError):
    """A forecaster that cannot be found, built, or that broke the protocol."""


class UnknownForecasterError(ForecasterError):
    """No installed forecaster has the asked name."""


class CheckpointError(ForecasterError):
    """A checkpoint that is unreadable or belongs to another model or grid."""


@runtime_checkable
class Forecaster(Protocol):
    """What every model offers the evaluator (see the module docstring)."""

    name: str
    stochastic: bool
    inputs: tuple[str, ...]

    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int) -> torch.Tensor:
        """:return: <torch.float32: B, K, horizon, H, W> occupancy probabilities."""
        ...


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------

def _entry_points() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available_forecasters() -> list[str]:
    """Sorted names of the installed forecasters."""
    return sorted(_entry_points())


def forecaster_class(name: str) -> type:
    """The class (or factory) registered under ``name``.

    :raises UnknownForecasterError: naming the installed ones.
    """
    eps = _entry_points()
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none"
        raise UnknownForecasterError(f"unknown model {name!r}; installed forecasters: {known}")
    try:
        return eps[name].load()
    except Exception as exc:  # a broken plug-in must not look like an unknown name
        raise ForecasterError(f"model {name!r} is registered as {eps[name].value!r} but cannot be "
                              f"imported: {type(exc).__name__}: {exc}") from exc


def create_forecaster(name: str, **config: Any) -> Forecaster:
    """Build the forecaster registered under ``name`` with keyword ``config``.

    ``grid=`` is passed on only when the constructor takes it (or ``**kwargs``), so models without
    a grid parameter still build from the same call.

    The protocol fields (``ogmbench.models.frames.PROTOCOL_KEYS``: frame, fill, speed samples,
    calibration) are not the model's: they are taken out of ``config`` and applied around the
    model (``ogmbench.models.frames.ProtocolForecaster``), the same for every model; a field
    whose name the constructor takes itself (cv-warp's ``fill``) stays the model's. Under
    ``frame="last_past"``, a class's ``protocol_defaults`` fill the fields a config leaves out
    (``lopr-all`` was trained with each past frame's own map: ``map_frame="ego"``).
    """
    from ogmbench.models.frames import ProtocolError, apply_protocol, split_config

    cls = forecaster_class(name)
    if config.get("frame") == "last_past":   # what the model needs in that frame, if unsaid
        config = {**getattr(cls, "protocol_defaults", {}), **config}
    try:
        config, protocol = split_config(config, constructor_keywords(cls))
    except (ProtocolError, TypeError) as exc:
        raise ForecasterError(f"model {name!r}: protocol {exc}") from None
    grid = config.get("grid")
    if "grid" in config and not _accepts(cls, "grid"):
        config = {k: v for k, v in config.items() if k != "grid"}
    try:
        model = cls(**config)
    except TypeError as exc:
        raise ForecasterError(f"cannot build model {name!r} with config {sorted(config)}: {exc}") \
            from exc
    check_forecaster(model)
    try:
        return apply_protocol(model, protocol, grid)
    except ProtocolError as exc:
        raise ForecasterError(f"model {name!r}: {exc}") from None


def constructor_keywords(cls) -> tuple[str, ...]:
    """The named keywords of ``cls``'s constructor (none known: empty)."""
    try:
        return tuple(inspect.signature(cls).parameters)
    except (TypeError, ValueError):
        return ()


def _accepts(cls, keyword: str) -> bool:
    try:
        params = inspect.signature(cls).parameters
    except (TypeError, ValueError):
        return False
    return keyword in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def check_forecaster(model: Any) -> None:
    """Raise ``ForecasterError`` unless ``model`` has the protocol's attributes."""
    missing = [a for a in ("name", "stochastic", "inputs", "predict") if not hasattr(model, a)]
    if missing:
        raise ForecasterError(f"{type(model).__name__} is not a Forecaster: missing {missing}")
    unknown = set(model.inputs) - set(MODALITIES)
    if "ogm" not in model.inputs or unknown:
        raise ForecasterError(f"{model.name}: inputs must include 'ogm' and be among {MODALITIES},"
                              f" got {tuple(model.inputs)}")


def count_parameters(model: Any) -> int | None:
    """Number of parameters: summed over a ``torch.nn.Module``, else ``model.num_parameters``,
    else ``None`` (unknown)."""
    if isinstance(model, torch.nn.Module):
        return int(sum(p.numel() for p in model.parameters()))
    value = getattr(model, "num_parameters", None)
    if callable(value):
        value = value()
    return None if value is None else int(value)


@dataclass(frozen=True)
class ForecasterInfo:
    """One line of ``ogmbench models``."""

    name: str
    target: str
    stochastic: bool | None = None
    inputs: tuple[str, ...] = ()
    parameters: int | None = None
    error: str | None = None
    parameter_groups: dict[str, int] | None = None  # from an optional model.parameter_groups()
    shipped: str | None = None  # file name of the shipped checkpoint, if any
    learned: bool = False
    shipped_parameters: int | None = None  # tensor elements of the shipped checkpoint
    shipped_inputs: tuple[str, ...] | None = None  # what the shipped checkpoint's model reads
    shipped_protocol: str | None = None  # the protocol the shipped default was trained under
    other_protocols: tuple[str, ...] = ()  # protocols with a checkpoint of their own (--protocol)


def describe_forecasters() -> list[ForecasterInfo]:
    """Name, stochastic or not, inputs and parameter count of every installed forecaster.

    Each is built with its default config to read these; one that fails to build is listed with
    its error instead of hiding the others.
    """
    infos = []
    for name, ep in sorted(_entry_points().items()):
        try:
            model = create_forecaster(name)
            groups = getattr(model, "parameter_groups", None)
            infos.append(ForecasterInfo(name, ep.value, bool(model.stochastic),
                                        tuple(model.inputs), count_parameters(model),
                                        parameter_groups=dict(groups()) if callable(groups)
                                        else None,
                                        learned=is_learned(model), **_shipped_facts(name)))
        except Exception as exc:  # listing must survive one broken plug-in
            infos.append(ForecasterInfo(name, ep.value, error=f"{type(exc).__name__}: {exc}"))
    return infos


def _shipped_facts(name: str) -> dict:
    """``shipped`` (file name) and ``shipped_parameters`` (elements of every tensor, read from
    the safetensors header; buffers such as normalisation statistics included) of the
    checkpoint shipped for ``name``, empty if none ships. The default config that
    ``count_parameters`` sees is often another size (``paper`` presets). ``shipped_inputs``:
    the inputs of the model the shipped config builds (it may read more than the default, e.g.
    a model under ``frame="last_past"`` also reads ``ego_pose``)."""
    shipped = shipped_checkpoint(name)
    if shipped is None:
        return {}
    facts = {"shipped": shipped.path.name,
             "shipped_protocol": shipped.record.get("protocol", "paper"),
             "other_protocols": tuple(
                 p for p in ("paper", "compensated")
                 if p != shipped.record.get("protocol", "paper")
                 and shipped_checkpoint(name, p) is not None)}
    if shipped.path.is_file():
        from safetensors import safe_open

        with safe_open(str(shipped.path), framework="pt") as f:
            facts["shipped_parameters"] = sum(math.prod(f.get_slice(k).get_shape())
                                              for k in f.keys())
            header = json.loads((f.metadata() or {}).get("ogmbench", "{}"))
        config = dict(header.get("config") or {})
        if "grid" in header:
            config["grid"] = GridSpec.from_dict(header["grid"])
        from ogmbench.models.frames import describe_protocol
        model = create_forecaster(name, **config)
        facts["shipped_inputs"] = tuple(model.inputs)
        facts["shipped_protocol"] = describe_protocol(model)["name"]
    return facts


# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------

@dataclass
class Checkpoint:
    """A loaded checkpoint: weights and what they belong to.

    :param state_dict: parameter and buffer tensors by name.
    :param model: registry name of the model that wrote it.
    :param grid: grid the model was trained on.
    :param config: constructor keywords to rebuild the model.
    :param sha256: hex digest of the file's bytes.
    """

    path: Path
    model: str
    grid: GridSpec
    config: dict = field(default_factory=dict)
    state_dict: dict[str, torch.Tensor] = field(default_factory=dict)
    sha256: str = ""
    extra: dict = field(default_factory=dict)


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_checkpoint(path: str | Path, model: Any, grid: GridSpec, config: dict | None = None,
                    extra: dict | None = None) -> str:
    """Write ``model``'s weights and identity to ``path``; return the file's SHA-256.

    ``.safetensors`` (recommended) stores tensors plus JSON metadata; any other suffix writes a
    ``torch.save`` dict of tensors and plain values, readable with ``weights_only=True``.

    :param config: JSON-serialisable constructor keywords (without ``grid``).
    """
    path = Path(path)
    state = model.state_dict() if hasattr(model, "state_dict") else {}
    state = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    header = {"ogmbench_checkpoint": CHECKPOINT_FORMAT, "model": model.name,
              "grid": grid.to_dict(), "config": config or {}, "extra": extra or {}}
    json.dumps(header)  # fail here, not half-way through a write, if config is not JSON
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".safetensors":
        from safetensors.torch import save_file
        save_file(state, str(path), metadata={"ogmbench": json.dumps(header)})
    else:
        torch.save({**header, "state_dict": state}, path)
    return file_sha256(path)


def load_checkpoint(path: str | Path, *, model: str | None = None,
                    grid: GridSpec | None = None) -> Checkpoint:
    """Read a checkpoint without unpickling objects and check what it belongs to.

    :param model: expected registry name; another raises ``CheckpointError``.
    :param grid: expected GridSpec; another raises ``CheckpointError``.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        if path.suffix == ".safetensors":
            from safetensors import safe_open
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
                state = {k: f.get_tensor(k) for k in f.keys()}
            if "ogmbench" not in meta:
                raise CheckpointError(f"{path}: safetensors file without ogmbench metadata "
                                      "(not written by ogmbench.models.registry.save_checkpoint)")
            header = json.loads(meta["ogmbench"])
        else:
            header = torch.load(path, map_location="cpu", weights_only=True)
            if not isinstance(header, dict):
                raise CheckpointError(f"{path}: not an ogmbench checkpoint")
            state = header.get("state_dict", {})
    except CheckpointError:
        raise
    except Exception as exc:  # corrupt file, pickled objects refused by weights_only, ...
        text = str(exc).strip()
        if "weights_only" in text or "Weights only load failed" in text:
            # torch's message advises weights_only=False, which would run the file's code
            reason = "it holds pickled objects, which are never unpickled"
        else:
            reason = text.splitlines()[0] if text else type(exc).__name__
        raise CheckpointError(f"{path}: cannot read checkpoint safely ({reason})") from None
    if header.get("ogmbench_checkpoint") != CHECKPOINT_FORMAT or "model" not in header:
        raise CheckpointError(f"{path}: not an ogmbench checkpoint of format {CHECKPOINT_FORMAT}")
    ckpt = Checkpoint(path=path, model=str(header["model"]),
                      grid=GridSpec.from_dict(header["grid"]),
                      config=dict(header.get("config") or {}), state_dict=dict(state),
                      sha256=file_sha256(path), extra=dict(header.get("extra") or {}))
    if model is not None and ckpt.model != model:
        raise CheckpointError(f"{path}: checkpoint belongs to model {ckpt.model!r}, not {model!r}")
    if grid is not None and ckpt.grid != grid:
        raise CheckpointError(f"{path}: checkpoint was trained on a {_grid_text(ckpt.grid)} grid; "
                              f"the store has a {_grid_text(grid)} grid")
    return ckpt


# --------------------------------------------------------------------------------------------
# Shipped checkpoints: <package>/weights/manifest.json beside the model's package
# --------------------------------------------------------------------------------------------

SHIPPED_DIR = "weights"
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class ShippedCheckpoint:
    """A checkpoint installed with the package that holds the model.

    The package of a forecaster's entry point (``lopr``, ``baselines``, or a plug-in's own)
    lists its trained weights in ``weights/manifest.json``: ``{"checkpoints": {key: {"file",
    "sha256", "protocol", "command", "store_recipe", "steps", "train_wall_s", "machine",
    ...}}}``. ``key`` is the model's name for its default checkpoint (what ``ogmbench evaluate
    --model NAME`` loads) and ``NAME@PROTOCOL`` for a checkpoint of another protocol
    (``ogmbench.models.frames.PROTOCOLS``: ``simvp@paper``), chosen with ``--protocol``.
    ``protocol`` is the one its training used (``"paper"`` when absent).
    """

    model: str
    path: Path
    sha256: str
    record: dict


def _manifest(package: str) -> dict:
    from importlib.resources import files
    try:
        entry = files(package) / SHIPPED_DIR / MANIFEST
        return json.loads(entry.read_text()) if entry.is_file() else {}
    except (ModuleNotFoundError, json.JSONDecodeError, OSError):
        return {}


def shipped_checkpoint(name: str, protocol: str | None = None) -> ShippedCheckpoint | None:
    """The checkpoint shipped for forecaster ``name`` (its default, or the one trained under
    ``protocol``), or None if its package ships none."""
    from importlib.resources import as_file, files

    ep = _entry_points().get(name)
    if ep is None:
        return None
    package = ep.module.split(".")[0]
    records = _manifest(package).get("checkpoints", {})
    if protocol is None:
        record = records.get(name)
    else:
        record = next((records[key] for key in (name, f"{name}@{protocol}") if key in records
                       and records[key].get("protocol", "paper") == protocol), None)
    if not record:
        return None
    with as_file(files(package) / SHIPPED_DIR / record["file"]) as path:
        return ShippedCheckpoint(name, Path(path), str(record["sha256"]), dict(record))


def is_learned(model: Any) -> bool:
    """True for a forecaster with parameters: scoring it needs trained weights."""
    return bool(count_parameters(model))


def resolve_checkpoint(name: str, checkpoint: str | Path | None, protocol: str | None = None
                       ) -> tuple[Path | None, ShippedCheckpoint | None]:
    """(checkpoint to load, the shipped record if that is what it is).

    A given ``checkpoint`` wins; else the shipped one of a learned model (of ``protocol`` when
    given); a learned model with neither is refused (``CheckpointError``): random weights are
    never scored.
    """
    if checkpoint is not None:
        return Path(checkpoint), None
    shipped = shipped_checkpoint(name, protocol)
    if shipped is not None:
        if not shipped.path.is_file():
            raise CheckpointError(f"{name}: shipped checkpoint {shipped.path} is missing from "
                                  "the installation")
        have = file_sha256(shipped.path)
        if have != shipped.sha256:  # replaced or damaged since it was shipped
            raise CheckpointError(f"{shipped.path}: sha256 {have[:12]} is not the {shipped.sha256[:12]} "
                                  f"its manifest lists; reinstall ogmbench, or pass the file as "
                                  f"--checkpoint to use it anyway")
        return shipped.path, shipped
    if is_learned(create_forecaster(name)):
        which = "" if protocol is None else f" under the {protocol} protocol"
        raise CheckpointError(f"{name}: a learned model and no checkpoint is shipped for it"
                              f"{which}; pass --checkpoint (train one: ogmbench train --model "
                              f"{name})")
    return None, None


def state_dict_misfit(want: dict, have: dict) -> str:
    """Why weights ``have`` do not load into a model whose ``state_dict()`` is ``want``: the first
    missing, unexpected or misshapen key and how many there are; "" when they fit."""
    missing = [k for k in want if k not in have]
    unexpected = [k for k in have if k not in want]
    shaped = [k for k in want if k in have and tuple(want[k].shape) != tuple(have[k].shape)]
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing, first {missing[0]!r}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected, first {unexpected[0]!r}")
    if shaped:
        k = shaped[0]
        parts.append(f"{len(shaped)} of another shape, first {k!r}: {tuple(have[k].shape)} in the "
                     f"checkpoint, {tuple(want[k].shape)} in the model")
    return "; ".join(parts)


def _grid_text(grid: GridSpec) -> str:
    return f"{grid.height}x{grid.width} cells at {grid.resolution:.4g} m"


def load_forecaster(name: str, *, grid: GridSpec | None = None,
                    checkpoint: str | Path | None = None, **config: Any
                    ) -> tuple[Forecaster, Checkpoint | None]:
    """Build forecaster ``name`` for ``grid`` and, if given, load and check ``checkpoint``.

    The checkpoint's recorded config is used as constructor keywords (``config`` overrides it).

    :return: (model, checkpoint or None).
    """
    ckpt = None
    if checkpoint is not None:
        ckpt = load_checkpoint(checkpoint, model=name, grid=grid)
        config = {**ckpt.config, **config}
    if grid is not None:
        config["grid"] = grid
    model = create_forecaster(name, **config)
    if ckpt is not None:
        if ckpt.state_dict and not hasattr(model, "load_state_dict"):
            raise CheckpointError(f"{ckpt.path}: model {name!r} has no weights to load")
        if hasattr(model, "load_state_dict"):
            misfit = state_dict_misfit(model.state_dict(), ckpt.state_dict)
            if misfit:
                raise CheckpointError(f"{ckpt.path}: weights do not fit model {name!r} ({misfit})")
            model.load_state_dict(ckpt.state_dict)
    if hasattr(model, "eval"):
        model.eval()
    return model, ckpt
