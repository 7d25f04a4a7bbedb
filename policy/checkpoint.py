"""Policy checkpoints: state dicts of named networks, the config that built them, and meta.

One ``torch.save`` file: ``{"format", "config", "meta", "state_dicts"}``. ``config`` and
``meta`` are JSON-like (stored after a JSON round trip, so tuples come back as lists and
non-JSON values fail at save time, not at load time). Loading into networks checks that the
file's config equals the expected one and names every field that differs, so a checkpoint
is never silently loaded into networks of another shape or meaning.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Mapping, Optional

import torch
from torch import nn

from core.errors import InputError

FORMAT = "handover.policy_checkpoint/1"


class CheckpointError(InputError, ValueError):
    """A checkpoint file that cannot be used as asked (wrong format, config or networks)."""


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    config: dict
    meta: dict
    state_dicts: dict  # network name -> state dict


def _plain(value, what: str, path: Path):
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: {what} must be JSON-like (dicts, lists, str, numbers, bools): {e}") from e


def _differences(found, expected, prefix: str = "") -> list[str]:
    if isinstance(found, dict) and isinstance(expected, dict):
        out = []
        for key in sorted(set(found) | set(expected), key=str):
            name = f"{prefix}.{key}" if prefix else str(key)
            if key not in found:
                out.append(f"{name}: missing in the file, expected {expected[key]!r}")
            elif key not in expected:
                out.append(f"{name}: {found[key]!r} in the file, not expected")
            else:
                out += _differences(found[key], expected[key], name)
        return out
    return [] if found == expected else [f"{prefix or 'config'}: {found!r} in the file, expected {expected!r}"]


def save_checkpoint(path: Path | str, networks: Mapping[str, nn.Module], config: dict, meta: dict) -> Path:
    """Write ``networks``' state dicts (CPU tensors), ``config`` and ``meta`` to ``path``;
    the file is replaced atomically (a crash mid-save leaves the previous one)."""
    path = Path(path)
    doc = {
        "format": FORMAT,
        "config": _plain(config, "config", path),
        "meta": _plain(meta, "meta", path),
        "state_dicts": {name: {k: v.detach().cpu() for k, v in net.state_dict().items()} for name, net in networks.items()},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(doc, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(
    path: Path | str,
    networks: Optional[Mapping[str, nn.Module]] = None,
    expected_config: Optional[dict] = None,
) -> Checkpoint:
    """Read a checkpoint. With ``expected_config``, refuse a file whose config differs (the
    error lists each differing field); with ``networks``, load each named network's state
    dict (strict: the file must hold exactly these names and keys)."""
    path = Path(path)
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:  # pickle / zip errors: not a checkpoint
        raise CheckpointError(f"{path}: not a readable policy checkpoint ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise CheckpointError(f"{path}: format {found!r}, expected {FORMAT!r}")
    if expected_config is not None:
        diff = _differences(doc["config"], _plain(expected_config, "expected config", path))
        if diff:
            raise CheckpointError(f"{path}: config does not match the networks asked for:\n  " + "\n  ".join(diff))
    if networks is not None:
        saved, wanted = set(doc["state_dicts"]), set(networks)
        if saved != wanted:
            raise CheckpointError(f"{path}: holds networks {sorted(saved)}, asked for {sorted(wanted)}")
        for name, net in networks.items():
            try:
                net.load_state_dict(doc["state_dicts"][name])
            except RuntimeError as e:
                raise CheckpointError(f"{path}: network {name!r} does not fit its saved weights: {e}") from e
    return Checkpoint(doc["config"], doc["meta"], doc["state_dicts"])
