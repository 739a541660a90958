"""Learning-rate factors for parts of the depth model (``optim.lr_multipliers``).

A key is either a parameter-name prefix (``"cost_volume_net.convs.ds_conv_0."``: every parameter whose
name starts with it; the longest matching prefix wins), or one parameter's full name followed by an index
of some of its elements (``"cost_volume_net.convs.ds_conv_0.conv1.weight[:, 32:]"``: integers and
``start:stop`` slices, one per leading dimension). Prefixes become optimiser parameter groups. An indexed
key scales the optimiser's step on those elements only, after each step: the elements end at
``before + k * (after - before)``, with ``k`` = the key's factor over the factor of the parameter's group.
For AdamW (decoupled weight decay) that is exactly a learning rate ``k`` times larger for those elements,
e.g. for depth planes added at weight 0 to a fine-tuned sweep while the old planes of the same
convolution keep the base rate.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

from simplerecon.core.errors import ConfigError

if TYPE_CHECKING:  # torch stays unimported for the config checks (CLI start-up)
    import torch
    import torch.nn as nn

__all__ = ["ElementRate", "check_multipliers", "element_rates", "install_element_rates", "lr_groups"]

_INDEXED = re.compile(r"^(?P<name>[^\[\]\s]+)\[(?P<index>[^\[\]]*)\]$")
_SLICE = re.compile(r"^(?P<start>-?\d+)?:(?P<stop>-?\d+)?$")


@dataclass(frozen=True)
class ElementRate:
    """An LR factor ``factor`` (relative to the parameter's group) on ``param[index]``."""

    param: nn.Parameter
    index: tuple[int | slice, ...]
    factor: float


def _parse_index(key: str, text: str) -> tuple[int | slice, ...]:
    """``":, 32:"`` -> (slice(None), slice(32, None)); ConfigError naming ``key`` otherwise."""
    out: list[int | slice] = []
    for part in (p.strip() for p in text.split(",")):
        m = _SLICE.match(part)
        if m:
            start, stop = (int(v) if v is not None else None for v in (m["start"], m["stop"]))
            out.append(slice(start, stop))
        elif re.fullmatch(r"-?\d+", part):
            out.append(int(part))
        else:
            raise ConfigError(
                f"optim.lr_multipliers[{key!r}]: index part {part!r} is not an integer or a start:stop slice"
            )
    return tuple(out)


def _split_key(key: str) -> tuple[str, tuple[int | slice, ...] | None]:
    """(prefix or parameter name, element index or None) of one ``lr_multipliers`` key."""
    if "[" not in key and "]" not in key:
        return key, None
    m = _INDEXED.match(key)
    if not m:
        raise ConfigError(f"optim.lr_multipliers[{key!r}]: write an indexed key as NAME[i, a:b, ...]")
    return m["name"], _parse_index(key, m["index"])


def check_multipliers(multipliers: dict[str, float]) -> None:
    """Check the keys' syntax and the factors (no model needed); ConfigError naming the bad key."""
    for key, factor in multipliers.items():
        if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not factor > 0:
            raise ConfigError(f"optim.lr_multipliers[{key!r}] must be a positive number, got {factor!r}")
        _split_key(key)


def _prefix_factor(name: str, prefixes: dict[str, float]) -> float:
    hits = [k for k in prefixes if name.startswith(k)]
    return float(prefixes[max(hits, key=len)]) if hits else 1.0


def _prefixes(multipliers: dict[str, float]) -> dict[str, float]:
    return {k: v for k, v in multipliers.items() if _split_key(k)[1] is None}


def lr_groups(model: nn.Module, multipliers: dict[str, float]) -> dict[float, list[nn.Parameter]]:
    """Trainable parameters of ``model`` by LR factor: the factor of the longest name prefix in
    ``multipliers`` that matches, else 1 (first group); indexed keys are left to :func:`element_rates`.
    Raises ConfigError for a key that matches nothing or a factor that is not a positive number."""
    check_multipliers(multipliers)
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    prefixes = _prefixes(multipliers)
    unused = [k for k in prefixes if not any(n.startswith(k) for n, _ in named)]
    if unused:
        raise ConfigError(f"optim.lr_multipliers: no parameter of the model starts with {', '.join(map(repr, unused))}")
    groups: dict[float, list[nn.Parameter]] = {1.0: []}
    for name, p in named:
        groups.setdefault(_prefix_factor(name, prefixes), []).append(p)
    return {f: ps for f, ps in groups.items() if ps}


def element_rates(model: nn.Module, multipliers: dict[str, float]) -> list[ElementRate]:
    """The indexed keys of ``multipliers`` as :class:`ElementRate` (factor relative to the parameter's
    group from :func:`lr_groups`). ConfigError for an unknown parameter or an index that does not fit it."""
    check_multipliers(multipliers)
    named = dict(model.named_parameters())
    prefixes = _prefixes(multipliers)
    rates, taken = [], {}  # parameter name -> elements already given a rate
    for key, factor in multipliers.items():
        name, index = _split_key(key)
        if index is None:
            continue
        p = named.get(name)
        if p is None or not p.requires_grad:
            raise ConfigError(f"optim.lr_multipliers[{key!r}]: the model has no trainable parameter {name!r}")
        try:
            n_sel = p.detach()[index].numel()
        except IndexError as e:
            raise ConfigError(
                f"optim.lr_multipliers[{key!r}]: {e} (the parameter's shape is {tuple(p.shape)})"
            ) from None
        if n_sel == 0:
            raise ConfigError(f"optim.lr_multipliers[{key!r}] selects no element of {tuple(p.shape)}")
        mask = taken.setdefault(name, p.detach().new_zeros(p.shape, dtype=bool))
        if mask[index].any():  # (the two steps would compound)
            raise ConfigError(f"optim.lr_multipliers[{key!r}] overlaps another indexed key of {name!r}")
        mask[index] = True
        rates.append(ElementRate(p, index, float(factor) / _prefix_factor(name, prefixes)))
    return rates


def install_element_rates(optimizer: torch.optim.Optimizer, rates: list[ElementRate]) -> None:
    """Scale ``optimizer``'s step on each rate's elements by its factor (module docstring), via step hooks."""
    import torch  # lazy: config.py imports this module for its checks, without torch

    rates = [r for r in rates if r.factor != 1.0]
    if not rates:
        return
    before: list[torch.Tensor] = []

    def pre(_opt, _args, _kwargs) -> None:
        before[:] = [r.param.detach()[r.index].clone() for r in rates]

    def post(_opt, _args, _kwargs) -> None:
        with torch.no_grad():
            for r, b in zip(rates, before):
                r.param[r.index] = b + r.factor * (r.param[r.index] - b)

    optimizer.register_step_pre_hook(pre)
    optimizer.register_step_post_hook(post)
