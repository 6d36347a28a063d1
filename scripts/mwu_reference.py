#!/usr/bin/env python3
"""Reference values of the Mann-Whitney U tests in src/stats.rs, printed by scipy.

Run: pip install scipy && python3 scripts/mwu_reference.py
(The numbers are hard-coded in src/stats.rs's tests; this script says how they were obtained.)
"""
import numpy as np
import scipy
from scipy.stats import mannwhitneyu

print("scipy", scipy.__version__)


def show(name, x, y, **kw):
    r = mannwhitneyu(x, y, alternative="two-sided", **kw)
    print(f"{name}: U1 = {r.statistic!r}, p = {r.pvalue!r}, r = {2 * r.statistic / (len(x) * len(y)) - 1!r}")


show("small exact", [1.1, 2.3, 3.5, 4.0, 5.2], [2.0, 6.1, 7.3, 8.8, 9.9, 10.4])
show("small asymptotic", [1.1, 2.3, 3.5, 4.0, 5.2], [2.0, 6.1, 7.3, 8.8, 9.9, 10.4], method="asymptotic")
show("small ties", [1, 2, 2, 3, 4], [2, 3, 5, 6, 7, 7])

# Large samples (n > 8 each: the normal approximation), distinct values.
x = np.array([(i * 37) % 101 + 0.5 for i in range(50)])
y = np.array([((i * 53) % 97) * 1.04 + 12.0 for i in range(60)])
assert len(set(x) | set(y)) == 110
show("large", x, y)
# The same rounded to multiples of 10: many ties.
show("large ties", np.round(x / 10) * 10, np.round(y / 10) * 10)
# Well separated, the paper's p < 1e-6 regime.
show("separated", x, y + 40.0)
show("one vs three", [10.0], [1.0, 2.0, 3.0])
show("all ties", [3.0, 3.0, 3.0], [3.0] * 4)
# One sample ≤ 8, the other large, no ties: still the exact distribution.
show("exact unbalanced", [20.5, 35.5, 61.5, 80.5], y[:25])
show("exact unbalanced, asymptotic", [20.5, 35.5, 61.5, 80.5], y[:25], method="asymptotic")
