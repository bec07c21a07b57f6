"""Composable, seeded link fault models (loss, delay, jitter, bursts, bandwidth, outages).

A link model turns one datagram sent at ``now`` into the list of its deliveries::

    model.transmit(datagram, now, rng) -> [(deliver_at_s, datagram), ...]   # [] = lost

Models never read a clock (``now`` is whatever time base the caller uses, virtual or
monotonic) and never touch a global RNG: every random draw comes from the injected
``numpy.random.Generator``, so a run is reproducible from one seed (see ``link_rng``).
Models may keep state (Gilbert-Elliott state, bandwidth queue, FIFO order), so one
instance serves exactly one link direction.

Configuration reference
=======================

``build_model(config, where=...)`` accepts a plain dict, the same shape as a TOML scenario
table. ``None`` or ``{}`` is an ideal link.  Three forms:

1. Shorthand (any subset of these keys)::

       delay_ms             fixed one-way delay, ms >= 0
       jitter_ms            extra random delay scale, ms >= 0
       jitter_distribution  "uniform" (on [0, jitter_ms], default) | "normal" (half-normal
                            |N(0, jitter_ms)|) | "exponential" (mean jitter_ms)
       reorder              bool, default false: false keeps FIFO order, true lets packets overtake
       loss                 independent (Bernoulli) loss probability in [0, 1]
       burst                {p_good_to_bad, p_bad_to_good, loss_good = 0, loss_bad = 1,
                             start_bad = false}: Gilbert-Elliott bursty loss
       duplicate            probability in [0, 1] that a datagram is delivered twice
       duplicate_gap_ms     ms >= 0 between the original and its copy (default 0)
       bandwidth_bps        serialisation rate, bits/s > 0 (28 bytes IP+UDP overhead per datagram)
       queue_bytes          bandwidth queue limit (default 64000) in wire bytes (datagram + 28)
                            not yet fully sent; a datagram that would exceed it is dropped
       outages              [[start_s, end_s], ...]: datagrams sent with start <= t < end are lost

   Shorthand always builds a ``Chain`` in this fixed order (only the stages whose keys are
   present)::

       outage -> burst -> loss -> duplicate -> bandwidth -> delay -> jitter

   So outages are judged at send time, losses happen before duplication (a lost datagram
   is not duplicated; both copies of a duplicate share the queue), and the queue sees the
   datagrams before the propagation delay and jitter. Secondary keys need their main key
   (``reorder``/``jitter_distribution`` need ``jitter_ms``, ``duplicate_gap_ms`` needs
   ``duplicate``, ``queue_bytes`` needs ``bandwidth_bps``).

2. Explicit chain, stages applied in the listed order::

       {"chain": [{"model": "delay", "delay_ms": 100}, {"model": "loss", "p": 0.1}]}

   Model names and their keys (required ones marked *)::

       ideal
       delay      delay_ms*
       jitter     jitter_ms*, distribution, reorder
       loss       p*
       burst      p_good_to_bad*, p_bad_to_good*, loss_good, loss_bad, start_bad
       duplicate  p*, gap_ms
       bandwidth  rate_bps*, queue_bytes, overhead_bytes
       outage     windows*            ([[start_s, end_s], ...])

   ``"model": "package.module:ClassName"`` names a plug-in: the class must have a
   ``transmit`` method and is instantiated with the entry's other keys as keyword arguments
   (passed through unconverted).

3. A single explicit model: ``{"model": "burst", "p_good_to_bad": 0.01, "p_bad_to_good": 0.3}``.

Per link, ``build_link(config, where)`` returns ``(uplink, downlink)`` models (uplink =
ground station -> vehicle). The link table holds keys common to both directions plus
optional ``uplink`` / ``downlink`` tables whose keys replace the common key of the same
name for that direction only. Every direction gets fresh model instances.

Mistakes raise ``FaultConfigError`` (a ``ValueError``) whose message starts with the dotted
path of the offending field, e.g. ``links.default.uplink.loss: must be a number in [0, 1],
got 'a lot'``.

Command-line shorthand: ``parse_shorthand("delay_ms=100,loss=0.2,reorder=true,outages=10-12;30-31.5")``
gives the shorthand dict; ``burst=P_GB/P_BG[/LOSS_GOOD[/LOSS_BAD]]`` sets a burst table.
``format_shorthand`` is its inverse (for logging a run's settings).

Conventions
===========

* Times are seconds on the caller's clock; ``Outage`` windows are compared with ``now``
  directly, so callers using a monotonic clock must pass run-relative time.
* In a ``Chain``, stage k+1 receives each output of stage k with its ``deliver_at`` as
  ``now``, in the order stage k produced them (not re-sorted by time).
* Gilbert-Elliott steps *after* the loss draw: a datagram is dropped according to the
  state the chain is in when it arrives, then the chain makes one transition.
"""
from __future__ import annotations

import importlib
import math
import numbers
import re
import zlib
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

__all__ = [
    "Delivery", "LinkModel", "FaultModel", "FaultConfigError",
    "Ideal", "FixedDelay", "Jitter", "BernoulliLoss", "GilbertElliott", "Duplicate",
    "Bandwidth", "Outage", "Chain",
    "build_model", "build_link", "link_rng", "parse_shorthand", "format_shorthand",
    "SHORTHAND_ORDER", "MODEL_NAMES", "JITTER_DISTRIBUTIONS",
]

Delivery = tuple[float, bytes]
JITTER_DISTRIBUTIONS = ("uniform", "normal", "exponential")


@runtime_checkable
class LinkModel(Protocol):
    """What a link direction needs: one datagram in, its deliveries out."""

    def transmit(self, datagram: bytes, now: float, rng: np.random.Generator) -> list[Delivery]:
        """Returns the deliveries (deliver_at_s, datagram): [] = lost, two entries = duplicated."""
        ...


class FaultConfigError(ValueError):
    """A scenario's fault configuration is wrong; the message starts with the field path."""

    path: str = ""  # dotted path of the offending field


def _error(path: str, problem: str, error: type[ValueError] = FaultConfigError) -> ValueError:
    exc = error(f"{path}: {problem}" if path else problem)
    if isinstance(exc, FaultConfigError):
        exc.path = path
    return exc


# --- parameter validation (shared by the classes and the config layer) ----------------------

def _is_number(value: object) -> bool:
    # bool is an int subclass, but `loss = true` is a mistake, not a probability of 1.
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _probability(value: object, field: str, error: type[ValueError] = ValueError) -> float:
    if not _is_number(value) or not 0.0 <= value <= 1.0:
        raise _error(field, f"must be a number in [0, 1], got {value!r}", error)
    return float(value)


def _non_negative(value: object, field: str, error: type[ValueError] = ValueError) -> float:
    if not _is_number(value) or value < 0:
        raise _error(field, f"must be a non-negative number, got {value!r}", error)
    return float(value)


def _positive(value: object, field: str, error: type[ValueError] = ValueError) -> float:
    if not _is_number(value) or value <= 0:
        raise _error(field, f"must be a positive number, got {value!r}", error)
    return float(value)


def _integer(value: object, field: str, minimum: int, error: type[ValueError] = ValueError) -> int:
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < minimum:
        raise _error(field, f"must be an integer >= {minimum}, got {value!r}", error)
    return int(value)


def _flag(value: object, field: str, error: type[ValueError] = ValueError) -> bool:
    if not isinstance(value, bool):
        raise _error(field, f"must be true or false, got {value!r}", error)
    return value


def _distribution(value: object, field: str, error: type[ValueError] = ValueError) -> str:
    if value not in JITTER_DISTRIBUTIONS:
        choices = ", ".join(repr(d) for d in JITTER_DISTRIBUTIONS)
        raise _error(field, f"must be one of {choices}, got {value!r}", error)
    return str(value)


def _windows(value: object, field: str, error: type[ValueError] = ValueError) -> list[tuple[float, float]]:
    if not isinstance(value, (list, tuple)):
        raise _error(field, f"must be a list of [start_s, end_s] pairs, got {value!r}", error)
    windows = []
    for i, pair in enumerate(value):
        if (not isinstance(pair, (list, tuple)) or len(pair) != 2
                or not all(_is_number(t) for t in pair) or not pair[0] < pair[1]):
            raise _error(f"{field}[{i}]", "must be a [start_s, end_s] pair of numbers with "
                                          f"start_s < end_s, got {pair!r}", error)
        windows.append((float(pair[0]), float(pair[1])))
    return sorted(windows)


# --- models ------------------------------------------------------------------------------------

class FaultModel:
    """Base of the built-in models: counts packets for reports, subclasses implement `_deliver`."""

    _PARAMS: tuple[str, ...] = ()  # constructor parameters, for repr

    def __init__(self) -> None:
        self.packets_in = 0    # datagrams offered
        self.packets_out = 0   # deliveries produced (copies included)
        self.lost = 0          # datagrams with no delivery
        self.duplicated = 0    # extra deliveries beyond the first

    def transmit(self, datagram: bytes, now: float, rng: np.random.Generator) -> list[Delivery]:
        """Returns the deliveries (deliver_at_s, datagram): [] = lost, two entries = duplicated."""
        deliveries = self._deliver(datagram, now, rng)
        self.packets_in += 1
        self.packets_out += len(deliveries)
        if not deliveries:
            self.lost += 1
        else:
            self.duplicated += len(deliveries) - 1
        return deliveries

    def _deliver(self, datagram: bytes, now: float, rng: np.random.Generator) -> list[Delivery]:
        raise NotImplementedError

    def counters(self) -> dict[str, int]:
        return {"packets_in": self.packets_in, "packets_out": self.packets_out,
                "lost": self.lost, "duplicated": self.duplicated}

    def __repr__(self) -> str:
        params = ", ".join(f"{name}={getattr(self, name)!r}" for name in self._PARAMS)
        return f"{type(self).__name__}({params})"


class Ideal(FaultModel):
    """Delivers every datagram immediately: the baseline link."""

    def _deliver(self, datagram, now, rng):
        return [(now, datagram)]


class FixedDelay(FaultModel):
    """Constant one-way (propagation) delay."""

    _PARAMS = ("delay_s",)

    def __init__(self, delay_s: float) -> None:
        super().__init__()
        self.delay_s = _non_negative(delay_s, "delay_s")

    def _deliver(self, datagram, now, rng):
        return [(now + self.delay_s, datagram)]


class Jitter(FaultModel):
    """Random extra delay >= 0; FIFO by default because a single radio link rarely reorders."""

    _PARAMS = ("jitter_s", "distribution", "reorder")

    def __init__(self, jitter_s: float, distribution: str = "uniform", reorder: bool = False) -> None:
        super().__init__()
        self.jitter_s = _non_negative(jitter_s, "jitter_s")
        self.distribution = _distribution(distribution, "distribution")
        self.reorder = _flag(reorder, "reorder")
        self._last_deliver_at = -math.inf

    def sample_s(self, rng: np.random.Generator) -> float:
        """One extra-delay draw (seconds) from the configured distribution."""
        if self.distribution == "uniform":
            return float(rng.uniform(0.0, self.jitter_s))
        if self.distribution == "normal":
            return abs(float(rng.normal(0.0, self.jitter_s)))
        return float(rng.exponential(self.jitter_s))

    def _deliver(self, datagram, now, rng):
        deliver_at = now + self.sample_s(rng)
        if not self.reorder:
            deliver_at = max(deliver_at, self._last_deliver_at)
            self._last_deliver_at = deliver_at
        return [(deliver_at, datagram)]


class BernoulliLoss(FaultModel):
    """Independent loss with probability p per datagram."""

    _PARAMS = ("p",)

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = _probability(p, "p")

    def _deliver(self, datagram, now, rng):
        return [] if rng.random() < self.p else [(now, datagram)]


class GilbertElliott(FaultModel):
    """Bursty loss: a two-state (good/bad) Markov chain stepped once per datagram.

    Convention: the datagram is lost with the loss probability of the *current* state, and
    the chain transitions *after* that draw. Two uniform draws per datagram, always.
    """

    _PARAMS = ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad", "start_bad")

    def __init__(self, p_good_to_bad: float, p_bad_to_good: float, loss_good: float = 0.0,
                 loss_bad: float = 1.0, start_bad: bool = False) -> None:
        super().__init__()
        self.p_good_to_bad = _probability(p_good_to_bad, "p_good_to_bad")
        self.p_bad_to_good = _probability(p_bad_to_good, "p_bad_to_good")
        self.loss_good = _probability(loss_good, "loss_good")
        self.loss_bad = _probability(loss_bad, "loss_bad")
        self.start_bad = _flag(start_bad, "start_bad")
        self.bad = self.start_bad

    def _deliver(self, datagram, now, rng):
        lost = rng.random() < (self.loss_bad if self.bad else self.loss_good)
        if rng.random() < (self.p_bad_to_good if self.bad else self.p_good_to_bad):
            self.bad = not self.bad
        return [] if lost else [(now, datagram)]

    def stationary_bad(self) -> float:
        """Long-run fraction of datagrams seen in the bad state (start state if the chain is frozen)."""
        leave = self.p_good_to_bad + self.p_bad_to_good
        if leave == 0.0:
            return 1.0 if self.start_bad else 0.0
        return self.p_good_to_bad / leave

    def stationary_loss(self) -> float:
        """Long-run loss probability: pi_bad * loss_bad + pi_good * loss_good."""
        pi_bad = self.stationary_bad()
        return pi_bad * self.loss_bad + (1.0 - pi_bad) * self.loss_good

    def _mean_run(self, lost_run: bool) -> float:
        # Stationary mean run length = P(X_t = x) / P(X_t = x, X_{t+1} != x), X = loss indicator.
        pi_bad = self.stationary_bad()
        states = ((1.0 - pi_bad, self.loss_good, self.p_good_to_bad),
                  (pi_bad, self.loss_bad, self.p_bad_to_good))
        in_run = lambda loss: loss if lost_run else 1.0 - loss  # noqa: E731
        p_x = sum(pi * in_run(loss) for pi, loss, _ in states)
        p_end = 0.0
        for s, (pi, loss, p_leave) in enumerate(states):
            for s_next, (_, loss_next, _) in enumerate(states):
                p_move = p_leave if s_next != s else 1.0 - p_leave
                p_end += pi * in_run(loss) * p_move * (1.0 - in_run(loss_next))
        return math.inf if p_end == 0.0 else p_x / p_end

    def mean_burst_length(self) -> float:
        """Mean run of consecutive losses (stationary); 1/p_bad_to_good when loss_bad=1, loss_good=0."""
        return self._mean_run(lost_run=True)

    def mean_gap_length(self) -> float:
        """Mean run of consecutive deliveries (stationary); 1/p_good_to_bad when loss_bad=1, loss_good=0."""
        return self._mean_run(lost_run=False)


class Duplicate(FaultModel):
    """With probability p delivers the datagram twice, the copy gap_s after the original."""

    _PARAMS = ("p", "gap_s")

    def __init__(self, p: float, gap_s: float = 0.0) -> None:
        super().__init__()
        self.p = _probability(p, "p")
        self.gap_s = _non_negative(gap_s, "gap_s")

    def _deliver(self, datagram, now, rng):
        if rng.random() < self.p:
            return [(now, datagram), (now + self.gap_s, datagram)]
        return [(now, datagram)]


class Bandwidth(FaultModel):
    """A serialising link of finite rate with a tail-drop queue.

    Each datagram occupies the link for (len + overhead_bytes) * 8 / rate_bps seconds and is
    delivered when its last bit is out: deliver_at = max(now, busy_until) + tx time. The
    queue holds the wire bytes (overhead included) of accepted datagrams not yet fully sent
    at `now`, the one being sent included; a datagram that would push it above
    queue_limit_bytes is dropped. Assumes calls arrive in (roughly) non-decreasing `now`.
    """

    _PARAMS = ("rate_bps", "queue_limit_bytes", "overhead_bytes")

    def __init__(self, rate_bps: float, queue_limit_bytes: int = 64000, overhead_bytes: int = 28) -> None:
        super().__init__()
        self.rate_bps = _positive(rate_bps, "rate_bps")
        self.queue_limit_bytes = _integer(queue_limit_bytes, "queue_limit_bytes", 1)
        self.overhead_bytes = _integer(overhead_bytes, "overhead_bytes", 0)
        self.dropped_queue_full = 0
        self.busy_until = -math.inf
        self._in_queue: deque[tuple[float, int]] = deque()  # (finish_s, wire_bytes), finish ascending
        self.queued_bytes = 0

    def tx_time_s(self, datagram_len: int) -> float:
        return (datagram_len + self.overhead_bytes) * 8 / self.rate_bps

    def _deliver(self, datagram, now, rng):
        while self._in_queue and self._in_queue[0][0] <= now:
            self.queued_bytes -= self._in_queue.popleft()[1]
        wire_bytes = len(datagram) + self.overhead_bytes
        if self.queued_bytes + wire_bytes > self.queue_limit_bytes:
            self.dropped_queue_full += 1
            return []
        self.busy_until = max(now, self.busy_until) + wire_bytes * 8 / self.rate_bps
        self._in_queue.append((self.busy_until, wire_bytes))
        self.queued_bytes += wire_bytes
        return [(self.busy_until, datagram)]

    def counters(self) -> dict[str, int]:
        return {**super().counters(), "dropped_queue_full": self.dropped_queue_full}


class Outage(FaultModel):
    """Scheduled link blackouts: datagrams with start_s <= now < end_s are lost."""

    _PARAMS = ("windows",)

    def __init__(self, windows: Sequence[Sequence[float]]) -> None:
        super().__init__()
        self.windows = _windows(windows, "windows")

    def in_outage(self, now: float) -> bool:
        return any(start <= now < end for start, end in self.windows)

    def _deliver(self, datagram, now, rng):
        return [] if self.in_outage(now) else [(now, datagram)]


class Chain(FaultModel):
    """Stages in series: every output of stage k enters stage k+1 at its deliver_at."""

    def __init__(self, models: Iterable[LinkModel] = ()) -> None:
        super().__init__()
        self.models = tuple(models)
        for i, model in enumerate(self.models):
            if not callable(getattr(model, "transmit", None)):
                raise ValueError(f"models[{i}]: {model!r} has no transmit() method")

    def _deliver(self, datagram, now, rng):
        deliveries = [(now, datagram)]
        for model in self.models:
            deliveries = [out for at, d in deliveries for out in model.transmit(d, at, rng)]
        return deliveries

    def __repr__(self) -> str:
        return f"Chain([{', '.join(repr(m) for m in self.models)}])"


# --- seeding -----------------------------------------------------------------------------------

def link_rng(run_seed: int, link_name: str, direction: str) -> np.random.Generator:
    """An independent, reproducible stream per (link, direction) derived from one run seed.

    Uses zlib.crc32 of the names as the spawn key: stable across processes, unlike hash().
    """
    if not isinstance(run_seed, numbers.Integral) or isinstance(run_seed, bool) or run_seed < 0:
        raise ValueError(f"run_seed: must be a non-negative integer, got {run_seed!r}")
    key = (zlib.crc32(link_name.encode("utf-8")), zlib.crc32(direction.encode("utf-8")))
    return np.random.default_rng(np.random.SeedSequence(entropy=int(run_seed), spawn_key=key))


# --- configuration -----------------------------------------------------------------------------

def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _cfg(check: Callable[..., Any], *args: Any) -> Callable[[object, str], Any]:
    """A config-field parser: the shared check, reporting the field path as a FaultConfigError."""
    return lambda value, path: check(value, path, *args, error=FaultConfigError)


def _ms(value: object, path: str) -> float:
    return _non_negative(value, path, FaultConfigError) / 1000.0


@dataclass(frozen=True)
class _Field:
    param: str                              # constructor keyword
    parse: Callable[[object, str], Any]     # (value, path) -> constructor value
    required: bool = False


_PROB = _cfg(_probability)
_BUILTINS: dict[str, tuple[type[FaultModel], dict[str, _Field]]] = {
    "ideal": (Ideal, {}),
    "delay": (FixedDelay, {"delay_ms": _Field("delay_s", _ms, True)}),
    "jitter": (Jitter, {"jitter_ms": _Field("jitter_s", _ms, True),
                        "distribution": _Field("distribution", _cfg(_distribution)),
                        "reorder": _Field("reorder", _cfg(_flag))}),
    "loss": (BernoulliLoss, {"p": _Field("p", _PROB, True)}),
    "burst": (GilbertElliott, {"p_good_to_bad": _Field("p_good_to_bad", _PROB, True),
                               "p_bad_to_good": _Field("p_bad_to_good", _PROB, True),
                               "loss_good": _Field("loss_good", _PROB),
                               "loss_bad": _Field("loss_bad", _PROB),
                               "start_bad": _Field("start_bad", _cfg(_flag))}),
    "duplicate": (Duplicate, {"p": _Field("p", _PROB, True), "gap_ms": _Field("gap_s", _ms)}),
    "bandwidth": (Bandwidth, {"rate_bps": _Field("rate_bps", _cfg(_positive), True),
                              "queue_bytes": _Field("queue_limit_bytes", _cfg(_integer, 1)),
                              "overhead_bytes": _Field("overhead_bytes", _cfg(_integer, 0))}),
    "outage": (Outage, {"windows": _Field("windows", _cfg(_windows), True)}),
}
MODEL_NAMES = tuple(_BUILTINS)

# Shorthand stages in chain order: (model name, {shorthand key: model field}); the first key
# of a stage is its main key. "burst" is special: its value is the model's own field table.
_SHORTHAND: tuple[tuple[str, dict[str, str]], ...] = (
    ("outage", {"outages": "windows"}),
    ("burst", {"burst": ""}),
    ("loss", {"loss": "p"}),
    ("duplicate", {"duplicate": "p", "duplicate_gap_ms": "gap_ms"}),
    ("bandwidth", {"bandwidth_bps": "rate_bps", "queue_bytes": "queue_bytes"}),
    ("delay", {"delay_ms": "delay_ms"}),
    ("jitter", {"jitter_ms": "jitter_ms", "jitter_distribution": "distribution", "reorder": "reorder"}),
)
SHORTHAND_ORDER = tuple(name for name, _ in _SHORTHAND)
_SHORTHAND_KEYS = tuple(key for _, keys in _SHORTHAND for key in keys)

PathOf = Callable[[str], str]  # config key -> dotted path where the user wrote it


def _require_table(value: object, path: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise _error(path, f"must be a table (dict), got {value!r}")
    return value


def _build_builtin(name: str, values: Mapping[str, tuple[object, str]], where: str) -> FaultModel:
    """values: model field -> (raw value, path of that value)."""
    cls, fields = _BUILTINS[name]
    for key, (_, path) in values.items():
        if key not in fields:
            valid = ", ".join(fields) or "(none)"
            raise _error(path, f"unknown key for model {name!r}; valid keys: {valid}")
    for key, field in fields.items():
        if field.required and key not in values:
            raise _error(where, f"model {name!r} needs {key}")
    kwargs = {fields[key].param: fields[key].parse(value, path) for key, (value, path) in values.items()}
    try:
        return cls(**kwargs)
    except ValueError as exc:  # fields are pre-checked; this is a safety net, not the main path
        raise _error(where, str(exc)) from exc


def _load_plugin(spec: str, path: str) -> type:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise _error(path, f"plug-in must be 'package.module:ClassName', got {spec!r}")
    try:
        obj: Any = importlib.import_module(module_name)
    except Exception as exc:  # any failure while importing user code is a config problem
        raise _error(path, f"cannot import module {module_name!r} "
                                  f"({type(exc).__name__}: {exc})") from exc
    try:
        for part in attr.split("."):
            obj = getattr(obj, part)
    except AttributeError as exc:
        raise _error(path, f"module {module_name!r} has no attribute {attr!r}") from exc
    if not callable(getattr(obj, "transmit", None)):
        raise _error(path, f"{spec!r} has no transmit() method, so it is not a link model")
    return obj


def _build_entry(entry: Mapping[str, Any], where: str, path_of: PathOf) -> LinkModel:
    """One explicit model table: {"model": name, **parameters}."""
    if "model" not in entry:
        raise _error(where, "missing 'model' (a built-in name or 'package.module:ClassName')")
    name = entry["model"]
    if not isinstance(name, str):
        raise _error(path_of("model"), f"must be a string, got {name!r}")
    params = {key: value for key, value in entry.items() if key != "model"}
    if ":" in name:
        cls = _load_plugin(name, path_of("model"))
        try:
            return cls(**params)
        except (TypeError, ValueError) as exc:
            raise _error(where, f"{name}(**{params!r}) failed: {exc}") from exc
    if name not in _BUILTINS:
        raise _error(path_of("model"), f"unknown model {name!r}; valid: {', '.join(MODEL_NAMES)}, "
                                              "or 'package.module:ClassName' for a plug-in")
    return _build_builtin(name, {key: (value, path_of(key)) for key, value in params.items()}, where)


def _build_shorthand(config: Mapping[str, Any], path_of: PathOf) -> Chain:
    stages: list[FaultModel] = []
    for name, keys in _SHORTHAND:
        present = [key for key in keys if key in config]
        if not present:
            continue
        main = next(iter(keys))
        if main not in config:
            raise _error(path_of(present[0]), f"needs {main} as well")
        if name == "burst":
            table = _require_table(config[main], path_of(main))
            values = {key: (value, f"{path_of(main)}.{key}") for key, value in table.items()}
        else:
            values = {keys[key]: (config[key], path_of(key)) for key in present}
        stages.append(_build_builtin(name, values, path_of(main)))
    return Chain(stages)


def _build(config: object, where: str, path_of: PathOf) -> LinkModel:
    if config is None:
        return Ideal()
    config = _require_table(config, where)
    if not config:
        return Ideal()
    if "model" in config:
        return _build_entry(config, where, path_of)
    if "chain" in config:
        others = sorted(key for key in config if key != "chain")
        if others:
            raise _error(path_of(others[0]), "cannot be combined with 'chain'; "
                                                    "put it in the chain as its own stage")
        entries = config["chain"]
        chain_path = path_of("chain")
        if not isinstance(entries, (list, tuple)):
            raise _error(chain_path, f"must be a list of model tables, got {entries!r}")
        models = []
        for i, entry in enumerate(entries):
            entry_path = f"{chain_path}[{i}]"
            entry = _require_table(entry, entry_path)
            models.append(_build_entry(entry, entry_path, lambda key, p=entry_path: f"{p}.{key}"))
        return Chain(models)
    for key in config:
        if key not in _SHORTHAND_KEYS:
            valid = ", ".join(("chain", "model") + _SHORTHAND_KEYS)
            raise _error(path_of(str(key)), f"unknown key; valid keys: {valid}")
    return _build_shorthand(config, path_of)


def build_model(config: Mapping[str, Any] | None, where: str = "") -> LinkModel:
    """A fresh model from a config table (see the module docstring); `where` prefixes error paths."""
    return _build(config, where, lambda key: _join(where, key))


def build_link(config: Mapping[str, Any] | None, where: str = "") -> tuple[LinkModel, LinkModel]:
    """(uplink, downlink) models for one link: common keys, overridden per direction.

    uplink = ground station -> vehicle, downlink = vehicle -> ground station. Each direction
    gets its own instances. Error paths point at where the key was written (common or override).
    """
    config = {} if config is None else dict(_require_table(config, where))
    overrides = {}
    for direction in ("uplink", "downlink"):
        table = config.pop(direction, None)
        overrides[direction] = {} if table is None else _require_table(table, _join(where, direction))
    models = []
    for direction, override in overrides.items():
        def path_of(key: str, direction=direction, override=override) -> str:
            return _join(_join(where, direction), key) if key in override else _join(where, key)
        models.append(_build({**config, **override}, _join(where, direction), path_of))
    return models[0], models[1]


# --- command-line shorthand --------------------------------------------------------------------

_NUMBER = r"(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_WINDOW = re.compile(rf"\s*({_NUMBER})\s*-\s*({_NUMBER})\s*")
_BURST_KEYS = ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad")


def _parse_scalar(text: str) -> bool | int | float | str:
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return text


def parse_shorthand(text: str, where: str = "") -> dict[str, Any]:
    """Parse "delay_ms=100,loss=0.2,reorder=true,outages=10-12;30-31.5" into a shorthand dict.

    Numbers become int/float, true/false bool; `outages` takes start-end pairs separated by
    ';', `burst` takes P_GB/P_BG[/LOSS_GOOD[/LOSS_BAD]]. Values are range-checked later, by
    build_model; this only checks syntax and key names. `where` prefixes error paths.
    """
    config: dict[str, Any] = {}
    if not text.strip():
        return config
    for item in text.split(","):
        key, equals, raw = (part.strip() for part in item.partition("="))
        if not equals or not key or not (raw or key == "outages"):  # "outages=" means none
            raise _error(where, f"expected key=value, got {item.strip()!r}")
        path = _join(where, key)
        if key not in _SHORTHAND_KEYS:
            raise _error(path, f"unknown key; valid keys: {', '.join(_SHORTHAND_KEYS)}")
        if key in config:
            raise _error(path, "given twice")
        if key == "outages":
            windows = []
            for window in raw.split(";") if raw else ():
                match = _WINDOW.fullmatch(window)
                if match is None:
                    raise _error(path, f"expected start_s-end_s pairs separated by ';', got {window!r}")
                windows.append([_parse_scalar(match[1]), _parse_scalar(match[2])])
            config[key] = windows
        elif key == "burst":
            parts = [_parse_scalar(part.strip()) for part in raw.split("/")]
            if not 2 <= len(parts) <= 4 or not all(_is_number(p) for p in parts):
                raise _error(path, f"expected P_GB/P_BG[/LOSS_GOOD[/LOSS_BAD]] numbers, got {raw!r}")
            config[key] = dict(zip(_BURST_KEYS, parts))
        else:
            config[key] = _parse_scalar(raw)
    return config


def _format_scalar(value: object, path: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    text = repr(value) if isinstance(value, float) else str(value)
    if not isinstance(value, (int, float, str)) or _parse_scalar(text) != value or not text.strip() \
            or any(c in text for c in ",=;/"):
        raise _error(path, f"cannot be written as shorthand: {value!r}")
    return text


def format_shorthand(config: Mapping[str, Any]) -> str:
    """The inverse of parse_shorthand for shorthand dicts (e.g. to log a run's settings)."""
    items = []
    for key, value in config.items():
        if key not in _SHORTHAND_KEYS:
            raise _error(key, "not a shorthand key")
        if key == "outages":
            windows = [f"{_format_scalar(a, key)}-{_format_scalar(b, key)}" for a, b in value]
            if not all(_WINDOW.fullmatch(w) for w in windows):
                raise _error(key, f"cannot be written as shorthand (negative times?): {value!r}")
            text = ";".join(windows)
        elif key == "burst":
            if not isinstance(value, Mapping):
                raise _error(key, f"must be a table (dict), got {value!r}")
            unknown = set(value) - set(_BURST_KEYS)
            if unknown:
                raise _error(f"burst.{sorted(unknown)[0]}", "cannot be written as shorthand")
            defaults = {"loss_good": 0.0, "loss_bad": 1.0}
            used = max(i for i, k in enumerate(_BURST_KEYS) if k in value or i < 2) + 1
            text = "/".join(_format_scalar(value.get(k, defaults.get(k)), f"burst.{k}") for k in _BURST_KEYS[:used])
        else:
            text = _format_scalar(value, key)
        items.append(f"{key}={text}")
    return ",".join(items)
