"""What the checkpoints of the agents and of the env server share: the version stamp, RNG states as text, and the
checks made when one is read.

`version_stamp()` names the software a checkpoint was written by; a checkpoint of another version is refused.
"""

from __future__ import annotations

import json

import numpy as np

from .. import __version__
from . import wire


def version_stamp() -> str:
    """The software version a checkpoint belongs to: the package version and the wire protocol version."""
    return f"momarl {__version__}, protocol {wire.PROTOCOL_VERSION}"


def rng_state_text(rng: np.random.Generator) -> str:
    """A generator's state as JSON text (its 128-bit words do not fit msgpack integers)."""
    return json.dumps(rng.bit_generator.state)


def set_rng_state(rng: np.random.Generator, text: str) -> None:
    rng.bit_generator.state = json.loads(text)


def unpack_checkpoint(data: bytes, name: str, kind: str, fmt: str, required: str) -> dict:
    """A checkpoint of format `fmt` (a `kind` one, holding `required`) written by this version; ValueError naming
    `name` otherwise."""
    try:
        ck = wire.unpack(data)
    except Exception as e:  # noqa: BLE001 - msgpack raises several types for garbage
        raise ValueError(f"{name} is not a checkpoint ({type(e).__name__})") from None
    if not isinstance(ck, dict) or ck.get("format") != fmt or required not in ck:
        raise ValueError(f"{name} is not a {kind} checkpoint of format {fmt}")
    if ck.get("version") != version_stamp():
        raise ValueError(f"{name} was written by {ck.get('version')}, this is {version_stamp()}")
    return ck
