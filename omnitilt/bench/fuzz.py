"""``omnitilt bench fuzz``: mutated payloads of every message type into ``decode``, for long runs.

Each payload is a valid message of the codec benchmark's corpus (every registered type, representative
sizes), mutated at the byte level and in its header: bit flips, truncation, insertion and deletion,
header-length edits, deep nesting, huge integers, NaN / Infinity literals, wrong types, bools for
numbers and numbers for bools, other dtypes (zero-size ones among them), huge and malformed shapes,
boundary and out-of-range values in fields and array buffers, unknown or missing keys, a few of these
stacked. Every payload is decoded (half with the expected class, half without) and the outcome
counted: refused with ``MessageError``, accepted with every field inside the bounds its spec states
(checked here independently, with numpy, from the spec's own numbers), accepted out of bounds, or any
other exception. Example ``i`` of a type is reproducible from ``--seed``, its label and ``i``.

    omnitilt bench fuzz [--per-type 100000] [--seed 0] [--only robot_state,command] [--json PATH]

Exits 1 when any payload raised something other than ``MessageError`` or was accepted out of bounds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import random
import struct
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bus import messages as m
from omnitilt.bench.codec import samples

Mutation = Callable[[bytes, random.Random], bytes]

# --------------------------------------------------------------------------------------------------
# Mutations: (valid payload, random source) -> payload

_MARK = "\u0000raw\u0000"  # a JSON string the header edits replace by raw text after serialising
_HUGE_POWERS = (18, 19, 20, 63, 64, 308, 309, 400, 4299, 4301)
_OTHER_DTYPES = ("|V0", "<U0", "|S0", "V8", "<U1", "|O", "<f4", ">f8", "<c16", "f8", "float64", "<i8", "|b1")
_SHAPES: tuple[Any, ...] = (
    [],
    [0],
    [-1],
    [0, 10**30],
    [10**12],
    [10**30, 0, 3],
    [7.0],
    [True],
    [[7]],
    "7",
    None,
)
_FLOATS = (math.nan, math.inf, -math.inf, 1e300, -1e300, 1e308, 5e-324, -0.0, 1e-6, 2.0, 3.3, 7.0, 1e4)


def _split(payload: bytes) -> tuple[dict[str, Any], bytes]:
    (hlen,) = struct.unpack_from("<I", payload, 4)
    return json.loads(payload[8 : 8 + hlen]), payload[8 + hlen :]


def _join(header: Any, buffers: bytes, rnd: random.Random, raw: str = "") -> bytes:
    """A payload of ``header`` (compact, as the encoder writes it, or spaced), ``_MARK`` replaced by
    ``raw``."""
    separators = (",", ":") if rnd.random() < 0.5 else (", ", ": ")
    text = json.dumps(header, separators=separators, allow_nan=True).replace(json.dumps(_MARK), raw)
    hb = text.encode()
    return m.MAGIC + struct.pack("<I", len(hb)) + hb + buffers


def _paths(node: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path to a value inside the header (dict keys and list indices)."""
    out = [path] if path else []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, value in items:
        out += _paths(value, (*path, key))
    return out


def _set(header: Any, path: tuple[Any, ...], value: Any) -> None:
    node = header
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


def _get(header: Any, path: tuple[Any, ...]) -> Any:
    for key in path:
        header = header[key]
    return header


def _edit(
    payload: bytes, rnd: random.Random, pick: Callable[[Any], bool], value: Callable[[Any], Any]
) -> bytes:
    """Replace a header value for which ``pick(value)`` holds by ``value(old)`` (``_MARK`` + raw text
    as a tuple ``(_MARK, text)``)."""
    header, buffers = _split(payload)
    paths = [p for p in _paths(header) if pick(_get(header, p))] or _paths(header)
    path = rnd.choice(paths)
    new = value(_get(header, path))
    raw = ""
    if isinstance(new, tuple):
        new, raw = new
    _set(header, path, new)
    return _join(header, buffers, rnd, raw)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def bit_flips(payload: bytes, rnd: random.Random) -> bytes:
    out = bytearray(payload)
    for _ in range(rnd.randint(1, 16)):
        i = rnd.randrange(len(out))
        out[i] ^= 1 << rnd.randrange(8)
    return bytes(out)


def header_bit_flips(payload: bytes, rnd: random.Random) -> bytes:
    (hlen,) = struct.unpack_from("<I", payload, 4)
    out = bytearray(payload)
    for _ in range(rnd.randint(1, 4)):
        i = 8 + rnd.randrange(hlen)
        out[i] ^= 1 << rnd.randrange(8)
    return bytes(out)


def truncate(payload: bytes, rnd: random.Random) -> bytes:
    return payload[: rnd.randrange(len(payload))]


def insert(payload: bytes, rnd: random.Random) -> bytes:
    i = rnd.randrange(len(payload) + 1)
    return payload[:i] + rnd.randbytes(rnd.choice((1, 2, 8, 64))) + payload[i:]


def delete(payload: bytes, rnd: random.Random) -> bytes:
    i = rnd.randrange(len(payload))
    return payload[:i] + payload[i + rnd.choice((1, 2, 8, 64)) :]


def header_length(payload: bytes, rnd: random.Random) -> bytes:
    (hlen,) = struct.unpack_from("<I", payload, 4)
    new = rnd.choice((0, 1, hlen - 1, hlen + 1, len(payload), m.MAX_HEADER_BYTES + 1, 2**32 - 1))
    return payload[:4] + struct.pack("<I", max(0, new)) + payload[8:]


def deep_nesting(payload: bytes, rnd: random.Random) -> bytes:
    depth = rnd.choice((m.MAX_JSON_DEPTH, m.MAX_HEADER_DEPTH - 1, m.MAX_HEADER_DEPTH, 100, 1000, 100_000))
    opener, closer = rnd.choice((("[", "]"), ('{"a":', "}")))
    return _edit(payload, rnd, lambda v: True, lambda v: (_MARK, opener * depth + "0" + closer * depth))


def huge_int(payload: bytes, rnd: random.Random) -> bytes:
    text = rnd.choice(("", "-")) + "1" + "0" * rnd.choice(_HUGE_POWERS)  # 10**k as JSON text
    return _edit(payload, rnd, _is_number, lambda v: (_MARK, text))


def non_finite_literal(payload: bytes, rnd: random.Random) -> bytes:
    literal = rnd.choice(("NaN", "Infinity", "-Infinity", "1e400", "-1e400"))
    return _edit(payload, rnd, _is_number, lambda v: (_MARK, literal))


def wrong_type(payload: bytes, rnd: random.Random) -> bytes:
    values: tuple[Any, ...] = ("x", "", [], [1], {}, {"a": 1}, None, True, 1, 1.5)
    return _edit(
        payload, rnd, lambda v: True, lambda v: rnd.choice([x for x in values if type(x) is not type(v)])
    )


def bool_for_number(payload: bytes, rnd: random.Random) -> bytes:
    return _edit(payload, rnd, _is_number, lambda v: rnd.choice((True, False)))


def number_for_bool(payload: bytes, rnd: random.Random) -> bytes:
    return _edit(payload, rnd, lambda v: isinstance(v, bool), lambda v: rnd.choice((0, 1, 1.0)))


def other_dtype(payload: bytes, rnd: random.Random) -> bytes:
    header, buffers = _split(payload)
    if not header["arrays"]:
        return wrong_type(payload, rnd)
    desc = rnd.choice(header["arrays"])
    desc[1] = rnd.choice(_OTHER_DTYPES)
    if rnd.random() < 0.5:
        desc[2] = rnd.choice(_SHAPES)
    return _join(header, buffers, rnd)


def huge_shape(payload: bytes, rnd: random.Random) -> bytes:
    header, buffers = _split(payload)
    if not header["arrays"]:
        return huge_int(payload, rnd)
    rnd.choice(header["arrays"])[2] = rnd.choice(_SHAPES)
    return _join(header, buffers, rnd)


def _bounds(cls: type[m.Message], name: str) -> tuple[float, float]:
    spec = _spec(cls, name)
    lo, hi = getattr(spec, "lo", -1e300), getattr(spec, "hi", 1e300)
    return (lo, hi) if isinstance(lo, float | int) and isinstance(hi, float | int) else (-1e300, 1e300)


def extreme_scalar(payload: bytes, rnd: random.Random) -> bytes:
    """A scalar field set to a float or integer at, just beyond or far beyond its bounds."""
    header, buffers = _split(payload)
    cls = m.message_types()[header["type"]]
    names = [n for n in header["fields"] if _is_number(header["fields"][n])]
    if not names:
        return wrong_type(payload, rnd)
    name = rnd.choice(names)
    lo, hi = _bounds(cls, name)
    edge = rnd.choice((lo, hi))
    choices = [edge, math.nextafter(edge, math.inf), math.nextafter(edge, -math.inf), *_FLOATS, 2**63, -1]
    header["fields"][name] = rnd.choice(choices)
    return _join(header, buffers, rnd)


def array_values(payload: bytes, rnd: random.Random) -> bytes:
    """Elements of an array buffer overwritten: non-finite, huge, a small perturbation (the rigid and
    unit tolerances) or random bytes."""
    header, buffers = _split(payload)
    (hlen,) = struct.unpack_from("<I", payload, 4)
    if not buffers:
        return extreme_scalar(payload, rnd)
    cls = m.message_types()[header["type"]]
    out = bytearray(payload)
    offset = 8 + hlen
    spans = []
    for name, dtype, shape in header["arrays"]:
        n = math.prod(shape) * np.dtype(dtype).itemsize
        spans.append((name, np.dtype(dtype), offset, n))
        offset += n
    name, dtype, start, n = rnd.choice([s for s in spans if s[3]] or spans)
    if not n:
        return truncate(payload, rnd)
    view = np.frombuffer(out, dtype, n // dtype.itemsize, start)
    for _ in range(rnd.randint(1, 3)):
        i = rnd.randrange(view.size)
        if dtype.kind != "f":
            view[i] = rnd.randrange(256)
            continue
        old = float(view[i])
        spec = _spec(cls, name)
        edges = [*(getattr(spec, "lo_each", None) or ()), *(getattr(spec, "hi_each", None) or ())]
        choices = [*_FLOATS, old + rnd.choice((1e-7, 1e-6, 5e-6, 1e-5, 2e-5, 1e-4)), old * -1.0]
        if edges:
            edge = rnd.choice(edges)
            choices += [edge, math.nextafter(edge, math.inf), math.nextafter(edge, -math.inf)]
        with np.errstate(over="ignore"):
            view[i] = rnd.choice(choices)
    return bytes(out)


def keys(payload: bytes, rnd: random.Random) -> bytes:
    """A header key removed, added or renamed; the type or schema changed; a descriptor doubled."""
    header, buffers = _split(payload)
    edit = rnd.randrange(6)
    if edit == 0:
        del header[rnd.choice(list(header))]
    elif edit == 1 and header["fields"]:
        del header["fields"][rnd.choice(list(header["fields"]))]
    elif edit == 2:
        header["fields"][rnd.choice(("bogus", "q", "T_b_p", "type", "x" * 1000))] = 1
    elif edit == 3:
        header["type"] = rnd.choice([*m.message_types(), "nope", "", "x" * 100_000])
    elif edit == 4:
        header["schema"] = rnd.choice((0, 2, -1, "1", 1.0, True, None))
    elif header["arrays"]:
        header["arrays"].append(list(rnd.choice(header["arrays"])))
    return _join(header, buffers, rnd)


def stacked(payload: bytes, rnd: random.Random) -> bytes:
    for _ in range(rnd.randint(2, 3)):
        mutation = rnd.choice([f for f in MUTATIONS.values() if f is not stacked])
        try:
            payload = mutation(payload, rnd)
        except Exception:  # the previous mutation left no header this one can edit: send what there is
            return payload
    return payload


MUTATIONS: dict[str, Mutation] = {
    f.__name__.replace("_", " "): f
    for f in (
        bit_flips,
        header_bit_flips,
        truncate,
        insert,
        delete,
        header_length,
        deep_nesting,
        huge_int,
        non_finite_literal,
        wrong_type,
        bool_for_number,
        number_for_bool,
        other_dtype,
        huge_shape,
        extreme_scalar,
        array_values,
        keys,
        stacked,
    )
}


# --------------------------------------------------------------------------------------------------
# Bounds, checked independently of the codec from the numbers in each field's spec


def _spec(cls: type[m.Message], name: str) -> Any:
    return next(f.metadata["spec"] for f in dataclasses.fields(cls) if f.name == name)  # type: ignore[arg-type]


def _json_depth(v: Any) -> int:
    if isinstance(v, dict | list):
        items = v.values() if isinstance(v, dict) else v
        return 1 + max((_json_depth(x) for x in items), default=0)
    return 0


def _plain_json(v: Any) -> bool:
    if isinstance(v, dict):
        return all(isinstance(k, str) for k in v) and all(_plain_json(x) for x in v.values())
    if isinstance(v, list):
        return all(_plain_json(x) for x in v)
    if isinstance(v, bool) or v is None:
        return True
    if isinstance(v, int):
        return abs(v) <= m.COUNTER_MAX
    if isinstance(v, float):
        return math.isfinite(v)
    if isinstance(v, str):
        try:
            v.encode("utf-8")
        except UnicodeEncodeError:
            return False
        return True
    return False


def _missing(x: np.ndarray, missing: float) -> bool:
    return bool(np.isnan(x).all()) if math.isnan(missing) else bool((x == missing).all())


def _array_violation(spec: Any, a: Any) -> str | None:
    if not isinstance(a, np.ndarray) or a.dtype != spec.dtype:
        return f"{type(a).__name__} {getattr(a, 'dtype', '')} is not a {spec.dtype} array"
    if a.ndim != len(spec.shape) or any(s is not None and s != n for s, n in zip(spec.shape, a.shape)):
        return f"shape {a.shape} does not match {spec.shape}"
    if a.size > m.MAX_ARRAY_ELEMENTS:
        return f"{a.size} elements"
    if spec.dtype.kind != "f" or not a.size:
        return None
    if spec.missing is not None and _missing(a, spec.missing):
        return None
    lo = np.reshape(spec.lo_each, a.shape) if spec.lo_each is not None else spec.lo
    hi = np.reshape(spec.hi_each, a.shape) if spec.hi_each is not None else spec.hi
    if not (np.isfinite(a).all() and (a >= lo).all() and (a <= hi).all()):
        return f"{a.tolist()} outside [{lo}, {hi}]"
    slack = 1e-12  # rounding: the codec sums products in another order than numpy
    if spec.form == "rigid":
        R = a[:3, :3]
        with np.errstate(over="ignore", invalid="ignore"):
            err, det = np.abs(R.T @ R - np.eye(3)).max(), np.linalg.det(R)
        if err > m.RIGID_TOL + slack or abs(det - 1.0) > m.RIGID_TOL + slack:
            return f"not rigid to {m.RIGID_TOL}: |RᵀR - I| = {err}, det = {det}"
    if spec.form == "unit" and abs(np.linalg.norm(a) - 1.0) > m.UNIT_TOL + slack:
        return f"norm {np.linalg.norm(a)} is not 1 ± {m.UNIT_TOL}"
    return None


def _violation(spec: Any, value: Any) -> str | None:
    """Why ``value`` is outside what ``spec`` states, or None."""
    kind = type(spec).__name__
    if kind == "_Array":
        return _array_violation(spec, value)
    if kind == "_Float":
        if type(value) is not float:
            return f"{type(value).__name__}, not float"
        ok = spec.lo <= value <= spec.hi or (
            spec.missing is not None
            and (value == spec.missing or (math.isnan(spec.missing) and math.isnan(value)))
        )
        return None if ok else f"{value!r} outside [{spec.lo}, {spec.hi}]"
    if kind == "_Int":
        ok = type(value) is int and spec.lo <= value <= spec.hi
        return None if ok else f"{value!r} is not an integer in [{spec.lo}, {spec.hi}]"
    if kind == "_Bool":
        return None if type(value) is bool else f"{value!r} is not a bool"
    if kind == "_Text":
        ok = type(value) is str and len(value) <= spec.max_len and _plain_json(value)
        ok = ok and (spec.choices is None or value in spec.choices)
        return None if ok else f"{value!r} is not text of at most {spec.max_len} characters"
    if kind == "_Json":
        ok = isinstance(value, spec.kind) and _plain_json(value) and _json_depth(value) <= m.MAX_JSON_DEPTH
        return None if ok else f"{value!r} is not plain JSON within {m.MAX_JSON_DEPTH} levels"
    return f"no bound check for spec {kind}"


def _related(msg: m.Message) -> str | None:
    if isinstance(msg, m.RgbdFrame) and msg.depth.shape != msg.color.shape[:2]:
        return f"depth {msg.depth.shape} and colour {msg.color.shape} differ"
    if isinstance(msg, m.SurfaceEstimate) and len(msg.cloud_b) != len(msg.cloud_rgb):
        return f"{len(msg.cloud_b)} points and {len(msg.cloud_rgb)} colours"
    return None


def violations(msg: m.Message) -> list[str]:
    """Every field of a decoded message outside the bounds its spec states ("field: why")."""
    out = []
    for f in dataclasses.fields(msg):  # type: ignore[arg-type]
        why = _violation(f.metadata["spec"], getattr(msg, f.name))
        if why is not None:
            out.append(f"{f.name}: {why}")
    why = _related(msg)
    return [*out, why] if why is not None else out


# --------------------------------------------------------------------------------------------------
# Running


@dataclasses.dataclass
class Tally:
    """The outcomes of one message type's payloads."""

    refused: int = 0
    accepted: int = 0
    out_of_bounds: int = 0
    other: int = 0
    slowest_s: float = 0.0
    slowest_mutation: str = ""
    examples: list[dict[str, Any]] = dataclasses.field(default_factory=list)

    def note(self, kind: str, detail: dict[str, Any]) -> None:
        if kind == "out_of_bounds":
            self.out_of_bounds += 1
        else:
            self.other += 1
        if len(self.examples) < 10:
            self.examples.append({"kind": kind, **detail})


def outcome(payload: bytes, expect: type[m.Message] | None) -> tuple[str, str]:
    """("refused" | "accepted" | "out_of_bounds" | "other", detail) of decoding ``payload``."""
    try:
        msg = m.decode(payload, expect)
    except m.MessageError:
        return "refused", ""
    except Exception as exc:
        return "other", f"{type(exc).__name__}: {exc}"[:500]
    problems = violations(msg)
    return ("out_of_bounds", "; ".join(problems)[:500]) if problems else ("accepted", "")


def run_type(label: str, msg: m.Message, n: int, seed: int, progress: Callable[[int], None]) -> Tally:
    """Decode ``n`` mutated payloads of ``msg``; example i uses the random source ``seed:label:i``."""
    payload = msg.encode()
    names = list(MUTATIONS)
    tally = Tally()
    for i in range(n):
        rnd = random.Random(f"{seed}:{label}:{i}")
        name = rnd.choice(names)
        mutated = MUTATIONS[name](payload, rnd)
        expect = type(msg) if i % 2 == 0 else None
        t0 = time.perf_counter()
        kind, detail = outcome(mutated, expect)
        elapsed = time.perf_counter() - t0
        if elapsed > tally.slowest_s:
            tally.slowest_s, tally.slowest_mutation = elapsed, name
        if kind == "refused":
            tally.refused += 1
        elif kind == "accepted":
            tally.accepted += 1
        else:
            tally.note(kind, {"example": i, "mutation": name, "detail": detail})
        if i % 1000 == 999:
            progress(i + 1)
    return tally


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="omnitilt bench fuzz", description=__doc__)
    parser.add_argument("--per-type", type=int, default=100_000, help="payloads per message (default 100000)")
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of every example's random source (default 0)"
    )
    parser.add_argument("--only", default="", help="comma-separated message types (default all)")
    parser.add_argument("--json", default=None, help="write the outcomes as JSON to this path")
    args = parser.parse_args(argv)
    if args.per_type < 1:
        parser.error(f"--per-type must be >= 1, got {args.per_type}")
    only = {t for t in args.only.split(",") if t}
    unknown = only - set(m.message_types())
    if unknown:
        parser.error(f"--only: unknown message type(s) {sorted(unknown)}; known: {sorted(m.message_types())}")

    results: dict[str, Tally] = {}
    t_start = time.monotonic()
    for label, msg in samples():
        if only and msg.TYPE not in only:
            continue
        t0 = time.monotonic()

        def progress(done: int, label: str = label, t0: float = t0) -> None:
            if done % 10_000 == 0 or done == args.per_type:
                print(f"  {label}: {done}/{args.per_type} in {time.monotonic() - t0:.0f} s", file=sys.stderr)

        results[label] = run_type(label, msg, args.per_type, args.seed, progress)

    print(
        f"{'message':<18} {'payloads':>9} {'refused':>9} {'accepted':>9} {'out of bounds':>14} "
        f"{'other exc.':>10} {'slowest ms':>11}  slowest mutation"
    )
    for label, t in results.items():
        total = t.refused + t.accepted + t.out_of_bounds + t.other
        print(
            f"{label:<18} {total:>9} {t.refused:>9} {t.accepted:>9} {t.out_of_bounds:>14} "
            f"{t.other:>10} {t.slowest_s * 1e3:>11.2f}  {t.slowest_mutation}"
        )
    bad = [(label, e) for label, t in results.items() for e in t.examples]
    for label, e in bad[:20]:
        print(
            f"{label} example {e['example']} ({e['mutation']}): {e['kind']}: {e['detail']}", file=sys.stderr
        )
    print(f"{time.monotonic() - t_start:.0f} s, seed {args.seed}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "per_type": args.per_type,
                    "seed": args.seed,
                    "results": {k: dataclasses.asdict(v) for k, v in results.items()},
                },
                f,
                indent=2,
            )
    return 1 if bad else 0
