"""Inference precision: fp32, bf16 with the precision-sensitive parts kept in fp32, and the automatic choice.

The depth network has six parts (:data:`PARTS`). Under ``bf16`` the parts in :data:`BF16_FP32_PARTS`
run in float32 (autocast off, inputs cast up) and the rest in bfloat16 autocast; ``bf16-all`` runs every
part in bf16 (for measurement). The parts kept in fp32 were chosen by measuring depth error on held-out
scans with the shipped weights (``benchmarks/precision_accuracy.py``; the table is in docs/benchmarks.md):
the cost volume in bf16 is what moves depth (mean |Δ log depth| against fp32 1.5e-2, δ<1.05 down 2 points;
with it in fp32 2.9e-3 and no change), and the log-depth heads, whose output bf16 would round to 8 mantissa
bits, cost one output channel in fp32 (2.6e-3 with both).

``auto`` (the default of :meth:`DepthModel.predict`) picks ``bf16`` only on a CPU with native bf16
arithmetic (avx512_bf16 or AMX: elsewhere oneDNN emulates bf16 and it is slower than fp32) and only for
weights whose bf16 accuracy was measured to hold; otherwise fp32. On CUDA ``auto`` is fp32 (pass
``fp16`` / ``bf16`` explicitly). :func:`describe_choice` says what was picked and why.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from simplerecon.core.errors import UserError

__all__ = [
    "PARTS",
    "BF16_FP32_PARTS",
    "PRECISIONS",
    "PrecisionChoice",
    "cpu_has_native_bf16",
    "choose_precision",
    "run_part",
    "META_BF16_CHECK",
    "bf16_check_holds",
    "MAX_BF16_REL_RISE",
]

#: The parts of the network, in forward order (names used by ``fp32_parts``).
PARTS = ("image_encoder", "matching", "cost_volume", "cv_encoder", "decoder", "heads")
#: Parts kept in float32 under ``bf16`` (measured, see the module docstring).
BF16_FP32_PARTS = frozenset({"cost_volume", "heads"})
#: Accepted ``precision`` values.
PRECISIONS = ("auto", "fp32", "bf16", "bf16-all", "fp16")

#: Weights-file metadata key of a bf16 accuracy check (JSON: fp32 / bf16 abs_rel on held-out scans, the
#: parts kept fp32, the scans): written by ``benchmarks/precision_accuracy.py --record``.
META_BF16_CHECK = "simplerecon.bf16_check"
#: Largest relative rise of abs_rel under bf16 for ``auto`` to pick it (2 %).
MAX_BF16_REL_RISE = 0.02

_DTYPES = {"bf16": torch.bfloat16, "bf16-all": torch.bfloat16, "fp16": torch.float16}


@dataclass(frozen=True)
class PrecisionChoice:
    """A resolved precision: ``name`` (fp32 / bf16 / bf16-all / fp16), the autocast dtype (None for
    fp32), the parts that stay fp32 and the reason for the choice (printed by the CLI)."""

    name: str
    dtype: torch.dtype | None
    fp32_parts: frozenset[str]
    reason: str

    def autocast(self, device: torch.device) -> contextlib.AbstractContextManager:
        """The autocast context of this choice on ``device`` (a null context for fp32)."""
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=device.type, dtype=self.dtype)


def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_has_native_bf16() -> bool:
    """True when this CPU has bf16 arithmetic units (avx512_bf16 or AMX), where oneDNN runs bf16 natively."""
    probes = [getattr(torch.cpu, n, None) for n in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    if all(callable(p) for p in probes):
        return any(bool(p()) for p in probes)
    flags = _cpu_flags()
    return "avx512_bf16" in flags or "amx_bf16" in flags


def choose_precision(precision: str | None, device: torch.device, bf16_validated: bool = False) -> PrecisionChoice:
    """Resolve ``precision`` (one of :data:`PRECISIONS`; None = fp32) for ``device``.

    ``bf16_validated``: the weights' bf16 accuracy was measured to hold (depth error within 2 % relative
    of fp32 on held-out scans); ``auto`` needs it to pick bf16."""
    p = (
        "fp32"
        if precision in (None, "fp32", "float32")
        else {"bfloat16": "bf16", "float16": "fp16"}.get(precision, precision)
    )
    if p not in PRECISIONS:
        raise UserError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if p == "fp16" and device.type != "cuda":
        raise UserError("fp16 is only supported on CUDA; use precision='bf16' on CPU")
    if p == "auto":
        if device.type != "cpu":
            return PrecisionChoice("fp32", None, frozenset(), f"auto: fp32 on {device.type} (pass fp16/bf16 to change)")
        if not cpu_has_native_bf16():
            return PrecisionChoice("fp32", None, frozenset(), "auto: fp32, this CPU has no avx512_bf16 / AMX")
        if not bf16_validated:
            return PrecisionChoice(
                "fp32", None, frozenset(), "auto: fp32, bf16 accuracy not validated for these weights"
            )
        p, why = "bf16", "auto: bf16 (native bf16 CPU, accuracy validated for these weights)"
    else:
        why = "requested"
    parts = BF16_FP32_PARTS if p == "bf16" else frozenset()
    return PrecisionChoice(p, _DTYPES.get(p), frozenset(parts), why)


def _to_fp32(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.float() if x.is_floating_point() else x
    if isinstance(x, (list, tuple)):
        return type(x)(_to_fp32(t) for t in x)
    return x


def run_part(part: str, fp32_parts: Collection[str], fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)``; when autocast is on and ``part`` is in ``fp32_parts``, with autocast off and
    floating tensor arguments (also inside lists) cast to float32."""
    dev = next((t.device.type for t in args if isinstance(t, torch.Tensor)), "cpu")
    if part in fp32_parts and torch.is_autocast_enabled(dev):
        with torch.autocast(device_type=dev, enabled=False):
            return fn(*_to_fp32(args), **kwargs)
    return fn(*args, **kwargs)


def bf16_check_holds(metadata: dict[str, str] | None) -> bool:
    """True when the weights' metadata records a bf16 check with the current fp32 parts whose abs_rel rose
    by at most :data:`MAX_BF16_REL_RISE` relative to fp32."""
    raw = (metadata or {}).get(META_BF16_CHECK)
    if not raw:
        return False
    try:
        rec = json.loads(raw)
        rise = float(rec["bf16_abs_rel"]) / float(rec["fp32_abs_rel"]) - 1.0
        return set(rec["fp32_parts"]) == set(BF16_FP32_PARTS) and rise <= MAX_BF16_REL_RISE
    except (ValueError, KeyError, TypeError, ZeroDivisionError):
        return False
