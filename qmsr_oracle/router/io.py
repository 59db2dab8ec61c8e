"""Saving and loading a router: safetensors weights and a JSON config beside them.

A router folder ``ROUTER/`` holds ``router.safetensors`` (the weights; no
pickle anywhere, ``torch.load`` is never used) and ``config.json`` (the
architecture, the loss weights, ``tau_rho``, the experts, the targets'
space and solver, the training data's fingerprint and the training record).
"""

from __future__ import annotations

import json
import pathlib

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from qmsr_oracle._util.atomic import atomic_output
from qmsr_oracle._util.jsonutil import clean_json
from qmsr_oracle.router.model import Router, RouterConfig
from qmsr_oracle.router.variants import DEFAULT_VARIANT

__all__ = ["save_router", "load_router", "WEIGHTS_NAME", "CONFIG_NAME", "ROUTER_FORMAT"]

WEIGHTS_NAME = "router.safetensors"
CONFIG_NAME = "config.json"
ROUTER_FORMAT = "qmsr-router"


def _atomic_write(path: pathlib.Path, write):
    with atomic_output(path) as tmp:
        write(str(tmp))


def save_router(router: Router, meta: dict, out) -> pathlib.Path:
    """Write ``out/router.safetensors`` and ``out/config.json`` (each replaced atomically)."""
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"`--out` {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in router.state_dict().items()}
    meta = dict(meta, format=ROUTER_FORMAT, version=1, architecture=router.config.as_dict())
    # the bytes written into the file atomic_output created (the user's umask; save_file would make it 0600)
    blob = save(tensors, metadata={"format": ROUTER_FORMAT})
    _atomic_write(out / WEIGHTS_NAME, lambda p: pathlib.Path(p).write_bytes(blob))
    _atomic_write(out / CONFIG_NAME, lambda p: pathlib.Path(p).write_text(json.dumps(clean_json(meta), indent=2) + "\n"))
    return out


def load_router(path) -> Router:
    """Load a router folder written by :func:`save_router` (or ``qmsr-oracle train``).

    Returns the :class:`Router` in eval mode, with its JSON config as the
    attribute ``meta`` (``meta["tau_rho"]``, ``meta["experts"]``, ...).
    Anything malformed raises ``ValueError`` naming the file.
    """
    path = pathlib.Path(path)
    cfg_path, w_path = path / CONFIG_NAME, path / WEIGHTS_NAME
    for p in (cfg_path, w_path):
        if not p.is_file():
            raise ValueError(f"`--router` {path}: missing `{p.name}` (a router folder written by `train`)")
    try:
        meta = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"`{cfg_path}`: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != ROUTER_FORMAT:
        raise ValueError(f"`{cfg_path}`: key `format` is not `{ROUTER_FORMAT}`")
    try:
        arch = meta["architecture"]
        cfg = RouterConfig(dim=arch["dim"], experts=tuple(arch["experts"]), hidden=arch["hidden"],
                           perspectives=arch["perspectives"], variant=arch.get("variant", DEFAULT_VARIANT))
        float(meta["tau_rho"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"`{cfg_path}`: invalid `architecture` or `tau_rho` ({type(exc).__name__}: {exc})") from None
    try:
        tensors = load_file(str(w_path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(f"`{w_path}`: not a readable safetensors file ({exc})") from None
    bad = [k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"`{w_path}`: the weights are not finite (tensor `{bad[0]}`"
                         + (f" and {len(bad) - 1} more" if len(bad) > 1 else "") + "); retrain the router")
    router = Router(cfg)
    try:
        router.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"`{w_path}`: weights do not fit the architecture of `{CONFIG_NAME}` ({first})") from None
    router.eval()
    router.meta = meta
    return router
