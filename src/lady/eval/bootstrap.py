"""Confidence intervals by a bootstrap over logs.

Frames of one log are strongly correlated (the same scene 0.5 s apart), so a confidence interval that
resamples frames is far too narrow; the unit of resampling is the log. :class:`LogBootstrapMetrics`
is :class:`lady.metrics.DrivingMetrics` that also keeps each log's sums and counts, and adds to its
``compute()`` the percentile interval of every mean over ``resamples`` resamplings of the logs:

    metric = LogBootstrapMetrics(PDMScorer(), resamples=1000, level=0.95)
    metric.set_logs(batch["log"]); update_metrics(metric, outputs, batch)
    metric.compute()  # {"pdms": ..., "ci_lo/pdms": ..., "ci_hi/pdms": ..., "ci_lo/pdms/merging": ...}

A difference between two planners (or two history lengths) is an effect only when it exceeds both
this interval and the spread over training seeds (docs/results.md). For two history lengths of one
planner, scored on the same frames, :func:`paired_difference` gives the interval of the difference
itself (both means from the same resampled logs), far narrower than the two marginal intervals.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from lady.data.schema import SCENARIO_FAMILIES
from lady.metrics.driving import DrivingMetrics
from lady.metrics.pdm import PDMScorer

CI_KEYS = ("pdms", "nc", "dac", "ttc", "ep", "c", "bon_pdms", "ade")
CI_KEYS_V2 = ("epdms", "nc", "dac", "ddc", "tlc", "ttc", "ep", "lk", "hc", "bon_epdms", "ade")


def bootstrap_interval(
    sums: np.ndarray, counts: np.ndarray, resamples: int = 1000, level: float = 0.95, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile interval of the pooled mean sum(sums) / sum(counts) when the L units are resampled.

    sums, counts (L, K) per unit (log) and key. Returns lo, hi (K,); NaN where no unit has a count.
    Units are drawn with replacement from those with a count for the key, so a key measured on a few
    logs gets the (wide) interval of a few logs.
    """
    if not 0 < level < 1 or resamples < 1:
        raise ValueError(f"bootstrap: level={level} must be in (0, 1) and resamples={resamples} >= 1")
    rng = np.random.default_rng(seed)
    k = sums.shape[1]
    lo, hi = np.full(k, np.nan), np.full(k, np.nan)
    for j in range(k):
        have = counts[:, j] > 0
        s, c = sums[have, j], counts[have, j]
        if not len(s):
            continue
        pick = rng.integers(0, len(s), size=(resamples, len(s)))  # (R, L)
        means = s[pick].sum(1) / c[pick].sum(1)
        lo[j], hi[j] = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return lo, hi


def paired_difference(
    a: LogBootstrapMetrics,
    b: LogBootstrapMetrics,
    key: str,
    resamples: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """mean_a - mean_b of ``key`` over all frames, and its percentile interval when the logs are
    resampled with replacement, the same draw for both (a paired bootstrap). ``a`` and ``b`` must have
    scored the same logs."""
    logs_a, sa, ca = a.per_log(key)
    logs_b, sb, cb = b.per_log(key)
    if logs_a != logs_b or not logs_a:
        raise ValueError(
            f"paired_difference: the two metrics scored different logs ({len(logs_a)} and "
            f"{len(logs_b)}); a paired interval needs the same logs"
        )
    if ca.sum() == 0 or cb.sum() == 0:
        raise ValueError(f"paired_difference: no frame has {key!r}")
    pick = np.random.default_rng(seed).integers(0, len(logs_a), size=(resamples, len(logs_a)))
    diffs = sa[pick].sum(1) / ca[pick].sum(1) - sb[pick].sum(1) / cb[pick].sum(1)
    lo, hi = np.quantile(diffs, [(1 - level) / 2, (1 + level) / 2])
    return float(sa.sum() / ca.sum() - sb.sum() / cb.sum()), float(lo), float(hi)


class LogBootstrapMetrics(DrivingMetrics):
    """:class:`DrivingMetrics` plus bootstrap-over-logs intervals (``ci_lo/<key>``, ``ci_hi/<key>``,
    and per tag ``ci_lo/<key>/<tag>``) for ``ci_keys``. Call :meth:`set_logs` with the batch's log
    names before each ``update``. Not synchronised across processes (evaluation runs in one)."""

    def __init__(
        self,
        scorer: PDMScorer,
        tags: Sequence[str] | None = SCENARIO_FAMILIES,
        ci_keys: Sequence[str] | None = None,
        resamples: int = 1000,
        level: float = 0.95,
        seed: int = 0,
        **kwargs,
    ) -> None:
        super().__init__(scorer, tags, **kwargs)
        if ci_keys is None:  # the default of the scorer's version
            ci_keys = CI_KEYS_V2 if self.main == "epdms" else CI_KEYS
        unknown = [k for k in ci_keys if k not in self.keys]
        if unknown:
            raise ValueError(f"ci_keys {unknown} are not metric keys; expected names from {list(self.keys)}")
        self.ci_keys = tuple(ci_keys)
        self.resamples, self.level, self.seed = int(resamples), float(level), int(seed)
        self._logs: list[str] | None = None
        self._per_log: dict[str, tuple[Tensor, Tensor]] = {}

    def set_logs(self, logs: Sequence[str]) -> None:
        """The log of each row of the next ``update``."""
        self._logs = list(logs)

    def _accumulate(self, values: dict[str, Tensor], scenario: Sequence[str] | None) -> None:
        super()._accumulate(values, scenario)
        batch = next(iter(values.values())).shape[0]
        if self._logs is None or len(self._logs) != batch:
            got = None if self._logs is None else len(self._logs)
            raise ValueError(
                f"LogBootstrapMetrics: set_logs() must give one log per row before update ({batch} rows, "
                f"{got} logs)"
            )
        member = self._groups(batch, scenario)  # (B, G)
        for row, log in enumerate(self._logs):
            table = torch.zeros(len(self.keys), dtype=torch.float64)
            present = torch.zeros_like(table)
            for j, key in enumerate(self.keys):
                if key in values:
                    table[j] = float(values[key][row])
                    present[j] = 1
            m = member[row].cpu()[:, None]  # (G, 1)
            sums, counts = self._per_log.get(
                log, (torch.zeros(m.shape[0], len(self.keys), dtype=torch.float64),) * 2
            )
            self._per_log[log] = (sums + m * table, counts + m * present)
        self._logs = None

    def reset(self) -> None:
        super().reset()
        self._per_log = {}

    def per_log(self, key: str) -> tuple[list[str], np.ndarray, np.ndarray]:
        """The scored logs (sorted) and each one's sum and count of ``key`` over all its frames (L,)."""
        logs = sorted(self._per_log)
        j = self.keys.index(key)
        sums = np.array([float(self._per_log[lg][0][0, j]) for lg in logs])
        counts = np.array([float(self._per_log[lg][1][0, j]) for lg in logs])
        return logs, sums, counts

    def compute(self) -> dict[str, float]:
        out = super().compute()
        if not self._per_log:
            return out
        sums = torch.stack([s for s, _ in self._per_log.values()]).numpy()  # (L, G, K)
        counts = torch.stack([c for _, c in self._per_log.values()]).numpy()
        cols = [self.keys.index(k) for k in self.ci_keys]
        for g, tag in enumerate(("", *self.tags)):
            lo, hi = bootstrap_interval(
                sums[:, g, cols], counts[:, g, cols], self.resamples, self.level, self.seed
            )
            for key, a, b in zip(self.ci_keys, lo, hi, strict=True):
                if np.isfinite(a):
                    name = key if not tag else f"{key}/{tag}"
                    out[f"ci_lo/{name}"], out[f"ci_hi/{name}"] = float(a), float(b)
        return out
