"""The controller bank file: a versioned, hashed JSON file written by ``aero-rt design``.

Layout (version 1)::

    { "format": "aero-rt-bank", "version": 1, "content_hash": "sha256:<hex>",
      "created_by": "aero-rt <version>", "config": {...}, "design_hash": "<hex>",
      "period_s": 0.02, "discretisation": "tustin",
      "inputs": ["V_mp", "V_my"], "outputs": ["theta", "psi"],
      "rga": [[...]], "pairing": [[input, output], ...], "selection": [[...]],
      "nu_gap": [...], "warnings": [...],
      "points": [ { "theta_eq", "theta_eq_deg", "u_eq", "x_eq", "eps_max", "gamma",
                    "stable", "cross_stable", "simplified", "simplified_continuous",
                    "full", "full_continuous", ... }, ... ] }

``content_hash`` is the SHA-256 of the canonical JSON (sorted keys, compact separators)
of every other key. Controllers are realisations ``A, B, C, D`` in NEGATIVE-FEEDBACK
ERROR FORM ``u = K (r - y)`` (deviation volts; applied voltage ``u_eq + u``);
``simplified`` holds one discrete SISO element per pairing entry, ``full`` the discrete
``n x n`` ``K_f``; ``*_continuous`` the same before discretisation. Points are sorted by
``theta_eq`` ascending.

:func:`load_bank` checks format, version, hash, period and every dimension, and refuses a
mismatch with one line saying which and how to regenerate; :func:`ensure_bank` designs and
caches the bank of a config when it is missing.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controllers.errors import BankFileError
from controllers.statespace import StateSpace

__all__ = [
    "BankData",
    "BankPoint",
    "cache_dir",
    "check_bank_data",
    "default_bank_path",
    "ensure_bank",
    "load_bank",
    "save_bank",
]

_REGEN = "regenerate with `aero-rt design --out FILE`"


@dataclass(frozen=True)
class BankPoint:
    """One equilibrium point of a loaded bank (discrete controllers ready to run)."""

    theta_eq: float
    u_eq: np.ndarray
    simplified: tuple[tuple[int, int, StateSpace], ...]
    full: StateSpace


@dataclass(frozen=True)
class BankData(Mapping[str, Any]):
    """A checked bank file: the raw dict (a read-only mapping) plus parsed arrays.

    ``BankData`` behaves as the file's dict (``data["points"]``), so it can be passed
    wherever the dict is expected (``SwitchedBank.from_data``).
    """

    data: dict[str, Any]
    path: Path | None
    period_s: float
    theta_eq: np.ndarray
    points: tuple[BankPoint, ...]
    pairing: tuple[tuple[int, int], ...]
    selection: np.ndarray

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.data)

    def __len__(self) -> int:
        return len(self.data)


def _fail(where: str, what: str) -> BankFileError:
    return BankFileError(f"bank file {where}: {what}; {_REGEN}")


def save_bank(path: str | Path, data: Mapping[str, Any]) -> Path:
    """Write a bank dict (as returned by ``design_bank``) atomically; returns the path.

    The content hash is recomputed so that the file is always self-consistent.
    """
    from controllers.design import content_hash

    body = dict(data)
    try:
        body["content_hash"] = content_hash(body)  # refuses NaN/inf before anything is written
    except ValueError:
        raise BankFileError(
            f"bank file {path}: not written, the bank holds non-finite numbers (NaN or inf); "
            f"expected finite controllers"
        ) from None
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(body, fh, indent=1, sort_keys=True, allow_nan=False)
            fh.write("\n")
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def _matrix(where: str, name: str, value: Any, rows: int | None, cols: int | None) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise _fail(where, f"{name} is not a numeric matrix") from None
    if arr.size == 0:
        arr = arr.reshape(rows or 0, cols or 0)
    if arr.ndim != 2:
        raise _fail(where, f"{name} has {arr.ndim} dimension(s), expected a matrix")
    if (rows is not None and arr.shape[0] != rows) or (cols is not None and arr.shape[1] != cols):
        raise _fail(where, f"{name} is {arr.shape[0]}x{arr.shape[1]}, expected {rows}x{cols}")
    if not np.all(np.isfinite(arr)):
        raise _fail(where, f"{name} has non-finite entries")
    return arr


def _system(where: str, name: str, d: Any, n_in: int, n_out: int, dt: float | None) -> StateSpace:
    if not isinstance(d, dict) or not all(k in d for k in "ABCD"):
        raise _fail(where, f"{name} lacks its A, B, C, D matrices")
    try:
        A = np.array(d["A"], dtype=float) if d["A"] else np.zeros((0, 0))
    except (TypeError, ValueError):
        raise _fail(where, f"{name}.A is not a numeric matrix") from None
    nx = A.shape[0] if A.ndim == 2 else -1
    A = _matrix(where, f"{name}.A", d["A"], nx, nx) if nx else np.zeros((0, 0))
    B = _matrix(where, f"{name}.B", d["B"], nx, n_in) if nx else np.zeros((0, n_in))
    C = _matrix(where, f"{name}.C", d["C"], n_out, nx) if nx else np.zeros((n_out, 0))
    D = _matrix(where, f"{name}.D", d["D"], n_out, n_in)
    return StateSpace(A, B, C, D, dt)


def _check(data: Any, where: str, expected_period_s: float | None) -> BankData:
    from controllers.design import BANK_FORMAT, BANK_VERSION, content_hash

    if not isinstance(data, dict) or data.get("format") != BANK_FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise _fail(where, f"format is {got!r}, expected {BANK_FORMAT!r}")
    version = data.get("version")
    if version != BANK_VERSION:
        raise _fail(where, f"version is {version!r}, this aero-rt reads version {BANK_VERSION}")
    try:
        expected_hash = content_hash(data)
    except ValueError:
        raise _fail(where, "holds non-finite numbers (NaN or inf)") from None
    if data.get("content_hash") != expected_hash:
        raise _fail(where, "content hash does not match its content (edited or corrupted)")
    period = data.get("period_s")
    if not isinstance(period, int | float) or not period > 0:
        raise _fail(where, f"period_s is {period!r}, expected a positive number")
    if expected_period_s is not None and not math.isclose(
        period, expected_period_s, rel_tol=1e-9, abs_tol=0.0
    ):
        raise _fail(
            where, f"designed for period {period:g} s, the loop runs at {expected_period_s:g} s"
        )
    inputs, outputs = data.get("inputs"), data.get("outputs")
    if not isinstance(inputs, list) or not isinstance(outputs, list) or len(inputs) != len(outputs):
        raise _fail(where, "inputs/outputs are not two lists of the same length")
    n = len(inputs)
    _matrix(where, "rga", data.get("rga"), n, n)
    selection = _matrix(where, "selection", data.get("selection"), n, n)
    pairs_raw = data.get("pairing")
    if not isinstance(pairs_raw, list) or len(pairs_raw) != n:
        raise _fail(where, f"pairing is not a list of {n} [input, output] pairs")
    pairs = []
    for pr in pairs_raw:
        if (not isinstance(pr, list) or len(pr) != 2
                or not all(isinstance(v, int) and 0 <= v < n for v in pr)):
            raise _fail(where, f"pairing entry {pr!r} is not an [input, output] pair below {n}")
        pairs.append((pr[0], pr[1]))
    if sorted(k for k, _ in pairs) != list(range(n)) or sorted(j for _, j in pairs) != list(
        range(n)
    ):
        raise _fail(where, "pairing is not a permutation")
    pts_raw = data.get("points")
    if not isinstance(pts_raw, list) or not pts_raw:
        raise _fail(where, "points is empty, expected at least one equilibrium point")
    points = []
    for i, pt in enumerate(pts_raw):
        tag = f"points[{i}]"
        if not isinstance(pt, dict):
            raise _fail(where, f"{tag} is not an object")
        th = pt.get("theta_eq")
        if not isinstance(th, int | float) or not math.isfinite(th):
            raise _fail(where, f"{tag}.theta_eq is {th!r}, expected a number (rad)")
        u_eq = _matrix(where, f"{tag}.u_eq", [pt.get("u_eq")], 1, n)[0]
        cross = pt.get("cross_stable")
        if not isinstance(cross, list) or len(cross) != len(pts_raw):
            raise _fail(where, f"{tag}.cross_stable has not one entry per point")
        simp_raw = pt.get("simplified")
        if not isinstance(simp_raw, list) or len(simp_raw) != n:
            raise _fail(where, f"{tag}.simplified has not one element per pairing entry")
        simp = []
        for e, el in enumerate(simp_raw):
            kj = (el.get("input"), el.get("output")) if isinstance(el, dict) else (None, None)
            if kj not in pairs:
                raise _fail(
                    where, f"{tag}.simplified[{e}] is for ({kj[0]}, {kj[1]}), not a paired element"
                )
            sys_kj = _system(where, f"{tag}.simplified[{e}]", el, 1, 1, period)
            simp.append((int(el["input"]), int(el["output"]), sys_kj))
        full = _system(where, f"{tag}.full", pt.get("full"), n, n, period)
        for key in ("simplified_continuous", "full_continuous"):
            if key not in pt:
                raise _fail(where, f"{tag}.{key} is missing")
        points.append(BankPoint(float(th), u_eq, tuple(simp), full))
    thetas = np.array([p.theta_eq for p in points])
    if np.any(np.diff(thetas) <= 0):
        raise _fail(where, "points are not sorted by theta_eq ascending")
    return BankData(
        data, None if where == "<data>" else Path(where), float(period), thetas, tuple(points),
        tuple(pairs), selection,
    )


def load_bank(path: str | Path, expected_period_s: float | None = None) -> BankData:
    """Read and check a bank file.

    Parameters
    ----------
    path : str or Path
        The JSON file written by ``aero-rt design``.
    expected_period_s : float, optional
        The loop period the bank will run at; a bank designed for another period is
        refused.

    Raises
    ------
    BankFileError
        with one line naming the file, what is wrong, and how to regenerate it.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise _fail(str(p), "not found") from None
    except UnicodeDecodeError as exc:
        raise _fail(str(p), f"not UTF-8 text (byte {exc.start}), so not a bank file") from None
    except OSError as exc:
        raise _fail(str(p), f"cannot be read ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise _fail(str(p), f"not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except RecursionError:
        raise _fail(str(p), "JSON nested too deeply for a bank file") from None
    return _check(data, str(p), expected_period_s)


def check_bank_data(data: Mapping[str, Any], expected_period_s: float | None = None) -> BankData:
    """The checks of :func:`load_bank` on an in-memory bank dict."""
    return _check(dict(data), "<data>", expected_period_s)


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/aero-rt``, or ``~/.cache/aero-rt``."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "aero-rt"


def default_bank_path(cfg: Any) -> Path:
    """Cache path of the bank of ``cfg``, named by its design hash."""
    from controllers.design import design_hash

    return cache_dir() / f"bank-{design_hash(cfg)[:16]}.json"


def ensure_bank(cfg: Any, path: str | Path | None = None) -> Path:
    """A path to a valid bank for ``cfg``, designing (and caching) it when missing.

    With ``path=None`` the bank lives in :func:`cache_dir`, named by the hash of the
    config's ``[plant]`` and ``[design]`` sections, so a changed config gets a new bank.
    An existing file is checked with :func:`load_bank` (period ``cfg.design.period_s``);
    a cached file that fails the check is redesigned, an explicit ``path`` that fails it
    is refused (it is the user's file).
    """
    from controllers.design import design_bank, design_hash

    explicit = path is not None
    p = Path(path) if path is not None else default_bank_path(cfg)
    if p.exists():
        try:
            bank = load_bank(p, expected_period_s=cfg.design.period_s)
        except BankFileError:
            if explicit:
                raise
        else:
            if explicit or bank.data.get("design_hash") == design_hash(cfg):
                return p
    save_bank(p, design_bank(cfg))
    return p
