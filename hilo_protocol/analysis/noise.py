"""Trial-to-trial noise from repeated validation rounds, next to controller differences.

Each validation round repeats every condition, so the spread of a condition's cost over
the rounds of a day measures the participant's trial-to-trial variability. For each
participant and day (and both days together):

- ``sd_within``: pooled SD over rounds of the three assisted controllers,
  ``sqrt(Σ (n_c − 1) s_c² / Σ (n_c − 1))``;
- for each pair (a, b): the difference of the controllers' mean costs ``diff``, its
  standard error from the noise alone ``se = sd_within · sqrt(1/n_a + 1/n_b)`` (for both
  days: of the mean of the two day means), and ``z = diff / se``. ``|z| < 2`` means the
  difference is within that participant's noise.

At the group level (:func:`power`): the SD across participants of each paired difference,
the RMS of the participants' noise-only SEs (if the two are alike, the participants'
differences are what noise alone would give), and the smallest difference a
Bonferroni-corrected paired t-test would detect with 80 % power with this many
participants (pingouin's ``power_ttest``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from hilo_protocol.analysis.stats import ALPHA, CONTROLLERS, PAIRS, _pg, _quiet

POWER = 0.8


def _pooled_sd(cells: pd.DataFrame) -> float:
    dof = (cells["n"] - 1).clip(lower=0)
    if dof.sum() < 1:
        return float("nan")
    return float(np.sqrt(((cells["sd"].fillna(0.0) ** 2) * dof).sum() / dof.sum()))


def noise(units: pd.DataFrame) -> pd.DataFrame:
    """One row per participant × day (and ``both``): noise and controller differences."""
    assisted = units[units["condition"].isin(CONTROLLERS)]
    rows = []
    for participant, person in assisted.groupby("participant", sort=True):
        days = sorted(int(d) for d in person["day"].unique())
        for day in [*days, "both"]:
            cells = person if day == "both" else person[person["day"] == day]
            if day == "both" and len(days) < 2:
                continue
            used = days if day == "both" else [day]
            sd = _pooled_sd(cells)
            mean_cost = float(cells["cost"].mean())
            row: dict[str, object] = {
                "participant": participant, "day": str(day),
                "rounds": int(cells["n"].min()) if len(cells) else 0,
                "sd_within": sd,
                "mean_cost": mean_cost,
            }
            row["cv_within"] = sd / mean_cost if mean_cost else np.nan
            for a, b in PAIRS:
                means: list[float] = []
                var = 0.0
                for d in used:
                    ca = cells[(cells["day"] == d) & (cells["condition"] == a)]
                    cb = cells[(cells["day"] == d) & (cells["condition"] == b)]
                    if ca.empty or cb.empty:
                        means = []
                        break
                    means.append(float(ca["cost"].iloc[0]) - float(cb["cost"].iloc[0]))
                    var += 1.0 / float(ca["n"].iloc[0]) + 1.0 / float(cb["n"].iloc[0])
                diff = float(np.mean(means)) if means else np.nan
                se = sd * np.sqrt(var) / len(used) if means else np.nan
                key = f"{a}-{b}"
                row[f"diff_{key}"] = diff
                row[f"se_{key}"] = se
                row[f"z_{key}"] = diff / se if se and np.isfinite(se) and se > 0 else np.nan
            rows.append(row)
    return pd.DataFrame(rows)


def power(one_way: pd.DataFrame | None, noise_table: pd.DataFrame) -> pd.DataFrame:
    """Group-level view of each pair: mean and SD of the paired difference across
    participants, the RMS noise-only SE, and the minimal detectable difference."""
    if one_way is None or one_way.empty:
        return pd.DataFrame()
    wide = one_way.pivot(index="participant", columns="controller", values="cost")
    n = len(wide)
    with _quiet():
        d_min = float(_pg().power_ttest(n=n, power=POWER, alpha=ALPHA / len(PAIRS),
                                        contrast="paired"))
    both = noise_table[noise_table["participant"].isin(wide.index)]
    day_rows = both[both["day"] == "both"]
    if day_rows.empty:  # one day analysed
        day_rows = both
    rows = []
    for a, b in PAIRS:
        diff = wide[a] - wide[b]
        se = day_rows[f"se_{a}-{b}"]
        sd = float(diff.std(ddof=1))
        rows.append({
            "pair": f"{a} − {b}", "n": n, "mean_diff": float(diff.mean()),
            "sd_diff_between": sd,
            "rms_se_noise": float(np.sqrt(np.nanmean(se ** 2))) if se.notna().any() else np.nan,
            "dz_detectable": d_min, "mdd": d_min * sd,
            "power_alpha": ALPHA / len(PAIRS)})
    return pd.DataFrame(rows)
