"""Latency statistics as the paper reports them (n, mean, std, quantiles, max), in ms.

Two ways to get them:

- ``summarize_ms(values)``: all values in memory, exact (empirical) quantiles.
- ``StreamingLatency``: bounded memory for recordings of hours. It keeps a fixed histogram
  (1 us bins up to ``fine_max_ms``, 1 % wide log bins beyond) and a streaming mean and
  variance (Welford, merged per batch). It also keeps the exact values up to ``exact_cap``;
  while it has them the quantiles are exact (numpy's linear interpolation, identical to
  ``summarize_ms``), beyond that they come from the histogram (within one bin: 1 us below
  ``fine_max_ms``). The summary says which in ``quantiles``.

Beside the empirical quantiles every summary carries the paper's normal-model ones
(``normal_model``: mean + z std, one-sided z), to show how a normal model understates the tail.
"""

from __future__ import annotations

import math

import numpy as np

QUANTILES = {"p50": 50.0, "p95": 95.0, "p99": 99.0, "p99_9": 99.9, "p99_99": 99.99}
# One-sided standard normal quantiles: the paper's 95/99/99.99 % figures are mean + z std.
NORMAL_Z = {"p95": 1.6448536269514722, "p99": 2.3263478740408408, "p99_9": 3.090232306167813,
            "p99_99": 3.7190164854556804}
TABLE_KEYS = ("n", "mean", "std", "p50", "p95", "p99", "p99_9", "p99_99", "max")
LABELS = {"n": "n", "mean": "mean", "std": "std", "min": "min", "p50": "p50", "p95": "p95", "p99": "p99",
          "p99_9": "p99.9", "p99_99": "p99.99", "max": "max"}

DEFAULT_EXACT_CAP = 1_000_000      # values kept for exact quantiles (8 MB)
DEFAULT_FINE_BIN_MS = 0.001        # 1 us
DEFAULT_FINE_MAX_MS = 50.0         # fine bins up to 50 ms (50 000 bins)
DEFAULT_LOG_RATIO = 1.01           # 1 % wide bins beyond
DEFAULT_LOG_MAX_MS = 1.0e7         # ~2.8 h; beyond that an overflow bin


def normal_model_ms(mean: float | None, std: float | None) -> dict:
    """The paper's normal-model quantiles: mean + z std for p95, p99, p99.9, p99.99."""
    if mean is None or std is None:
        return {k: None for k in NORMAL_Z}
    return {k: float(mean + z * std) for k, z in NORMAL_Z.items()}


def _empty_summary() -> dict:
    return {"n": 0, "mean": None, "std": None, "min": None, **{k: None for k in QUANTILES}, "max": None,
            "quantiles": "exact", "normal_model": normal_model_ms(None, None)}


def summarize_ms(values_ms) -> dict:
    """Summary of latencies in milliseconds: n, mean, std, min, empirical quantiles, max.

    Quantiles are empirical (numpy's default linear interpolation); ``normal_model`` holds
    mean + z std beside them.
    """
    v = np.asarray(values_ms, dtype=float)
    if v.size == 0:
        return _empty_summary()
    out = {"n": int(v.size), "mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
           "min": float(v.min())}
    qs = np.percentile(v, list(QUANTILES.values()))
    out.update({k: float(q) for k, q in zip(QUANTILES, qs)})
    out["max"] = float(v.max())
    out["quantiles"] = "exact"
    out["normal_model"] = normal_model_ms(out["mean"], out["std"])
    return out


class StreamingLatency:
    """Latency statistics in bounded memory (see the module docstring). Values in ms."""

    _BATCH = 4096

    def __init__(self, *, exact_cap: int = DEFAULT_EXACT_CAP, fine_bin_ms: float = DEFAULT_FINE_BIN_MS,
                 fine_max_ms: float = DEFAULT_FINE_MAX_MS, log_ratio: float = DEFAULT_LOG_RATIO,
                 log_max_ms: float = DEFAULT_LOG_MAX_MS):
        if not (fine_bin_ms > 0 and fine_max_ms > fine_bin_ms and log_ratio > 1 and log_max_ms > fine_max_ms):
            raise ValueError("histogram layout: need 0 < fine_bin_ms < fine_max_ms < log_max_ms and log_ratio > 1")
        self.exact_cap = int(exact_cap)
        self.fine_bin_ms = float(fine_bin_ms)
        self.n_fine = int(round(fine_max_ms / fine_bin_ms))
        self.fine_max_ms = self.n_fine * self.fine_bin_ms
        n_log = int(math.ceil(math.log(log_max_ms / self.fine_max_ms) / math.log(log_ratio)))
        log_edges = self.fine_max_ms * log_ratio ** np.arange(n_log + 1)
        # Edges of every bin; bin 0 is the underflow (< 0), the last the overflow (>= last edge).
        self.edges_ms = np.concatenate(([-np.inf], np.arange(self.n_fine + 1) * self.fine_bin_ms,
                                        log_edges[1:], [np.inf]))
        self._log_edges = log_edges
        self._log_ratio = float(log_ratio)
        self.counts = np.zeros(len(self.edges_ms) - 1, dtype=np.int64)
        self.n = 0
        self.mean = 0.0
        self._m2 = 0.0
        self.min = math.inf
        self.max = -math.inf
        self._exact: list[np.ndarray] | None = []
        self._exact_n = 0
        self._buf: list[float] = []

    # ---- adding ----
    def add(self, value_ms: float) -> None:
        self._buf.append(value_ms)
        if len(self._buf) >= self._BATCH:
            self._flush()

    def add_many(self, values_ms) -> None:
        self._flush()
        self._add_array(np.asarray(values_ms, dtype=float).ravel())

    def _flush(self) -> None:
        if self._buf:
            v = np.array(self._buf, dtype=float)
            self._buf = []
            self._add_array(v)

    def _bin_index(self, v: np.ndarray) -> np.ndarray:
        idx = np.empty(v.shape, dtype=np.int64)
        neg = v < 0
        fine = (~neg) & (v < self.fine_max_ms)
        coarse = v >= self.fine_max_ms
        idx[neg] = 0
        idx[fine] = 1 + np.minimum((v[fine] / self.fine_bin_ms).astype(np.int64), self.n_fine - 1)
        if coarse.any():
            k = np.searchsorted(self._log_edges, v[coarse], side="right") - 1   # 0..n_log (n_log: overflow)
            idx[coarse] = 1 + self.n_fine + k
        return idx

    def _add_array(self, v: np.ndarray) -> None:
        v = v[np.isfinite(v)]
        if v.size == 0:
            return
        nb = int(v.size)
        mb = float(v.mean())
        m2b = float(((v - mb) ** 2).sum())
        n = self.n
        delta = mb - self.mean
        tot = n + nb
        self.mean += delta * nb / tot
        self._m2 += m2b + delta * delta * n * nb / tot
        self.n = tot
        self.min = min(self.min, float(v.min()))
        self.max = max(self.max, float(v.max()))
        self.counts += np.bincount(self._bin_index(v), minlength=len(self.counts))
        if self._exact is not None:
            if self._exact_n + nb <= self.exact_cap:
                self._exact.append(v.copy())
                self._exact_n += nb
            else:
                self._exact = None      # from now on: histogram quantiles

    # ---- reading ----
    @property
    def exact(self) -> bool:
        self._flush()
        return self._exact is not None

    def values(self) -> np.ndarray | None:
        """All values (ms) while under ``exact_cap``, else None."""
        self._flush()
        if self._exact is None:
            return None
        return np.concatenate(self._exact) if self._exact else np.zeros(0)

    @property
    def std(self) -> float:
        return math.sqrt(self._m2 / (self.n - 1)) if self.n > 1 else 0.0

    def histogram_quantile(self, q_percent: float) -> float:
        """Quantile from the histogram: the order statistic at rank q (n - 1), interpolated in its bin."""
        self._flush()
        if self.n == 0:
            return math.nan
        rank = q_percent / 100.0 * (self.n - 1)
        cum = np.cumsum(self.counts)
        b = int(np.searchsorted(cum, rank, side="right"))
        b = min(b, len(self.counts) - 1)
        before = cum[b - 1] if b > 0 else 0
        lo, hi = self.edges_ms[b], self.edges_ms[b + 1]
        lo = max(lo, self.min)
        hi = min(hi, self.max)
        if not (np.isfinite(lo) and np.isfinite(hi)) or self.counts[b] == 0:
            return float(min(max(lo if np.isfinite(lo) else self.min, self.min), self.max))
        frac = (rank - before + 0.5) / self.counts[b]
        return float(min(max(lo + (hi - lo) * min(max(frac, 0.0), 1.0), self.min), self.max))

    def summary(self) -> dict:
        self._flush()
        if self.n == 0:
            return _empty_summary()
        values = self.values()
        if values is not None:
            out = summarize_ms(values)
            # Same numbers as the streaming ones up to rounding; keep the exact ones.
            return out
        out = {"n": int(self.n), "mean": float(self.mean), "std": float(self.std), "min": float(self.min)}
        out.update({k: self.histogram_quantile(q) for k, q in QUANTILES.items()})
        out["max"] = float(self.max)
        out["quantiles"] = (f"histogram ({self.fine_bin_ms * 1000:g} us bins up to {self.fine_max_ms:g} ms, "
                            f"{(self._log_ratio - 1) * 100:g} % log bins beyond; more than {self.exact_cap} values)")
        out["normal_model"] = normal_model_ms(out["mean"], out["std"])
        return out

    def rebinned(self, lo_ms: float, hi_ms: float, n_bins: int) -> tuple[np.ndarray, np.ndarray]:
        """Counts in ``n_bins`` equal bins over [lo_ms, hi_ms] (for figures); (counts, edges).

        Exact values when kept; otherwise each histogram bin's count goes to the display bin
        holding its centre (fine bins are 1 us wide, finer than any display bin).
        """
        self._flush()
        edges = np.linspace(lo_ms, hi_ms, n_bins + 1)
        values = self.values()
        if values is not None:
            counts, _ = np.histogram(values, bins=edges)
            return counts, edges
        e = self.edges_ms
        centres = np.where(np.isfinite(e[:-1]) & np.isfinite(e[1:]), (e[:-1] + e[1:]) / 2,
                           np.where(np.isfinite(e[:-1]), e[:-1], e[1:]))
        centres = np.clip(centres, self.min, self.max)
        keep = (self.counts > 0) & (centres >= lo_ms) & (centres <= hi_ms)
        counts, _ = np.histogram(centres[keep], bins=edges, weights=self.counts[keep])
        return counts.astype(np.int64), edges


def format_table(summary: dict, *, title: str = "sensing-to-actuation latency (ms)") -> str:
    """The summary as the paper's table: empirical values, and the normal model beside the quantiles."""
    normal = summary.get("normal_model") or {}
    lines = [title]
    if normal and summary.get("n"):
        lines.append(f"  {'':>7}  {'empirical':>10}  {'normal model (mean + z std)':>27}")
    for k in TABLE_KEYS:
        v = summary.get(k)
        text = "-" if v is None else (f"{v:d}" if k == "n" else f"{v:.3f}")
        row = f"  {LABELS[k]:>7}  {text:>10}"
        if k in normal and normal[k] is not None:
            row += f"  {normal[k]:>27.3f}"
        lines.append(row)
    if summary.get("quantiles") and summary.get("quantiles") != "exact" and summary.get("n"):
        lines.append(f"  quantiles: {summary['quantiles']}")
    return "\n".join(lines)


def format_hops_table(hops: dict, *, title: str = "per hop (ms)") -> str:
    """One row per hop: n, mean, p50, p99, p99.9, p99.99, max."""
    cols = ("n", "mean", "p50", "p99", "p99_9", "p99_99", "max")
    width = max([len(h) for h in hops] + [4])
    lines = [title, "  " + f"{'hop':<{width}}" + "".join(f"{LABELS[c]:>10}" for c in cols)]
    for hop, s in hops.items():
        cells = []
        for c in cols:
            v = s.get(c)
            cells.append(f"{'-':>10}" if v is None else (f"{v:>10d}" if c == "n" else f"{v:>10.3f}"))
        lines.append("  " + f"{hop:<{width}}" + "".join(cells))
    return "\n".join(lines)
