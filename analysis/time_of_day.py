"""Time-of-day maps: a map conditioned on the hour, built from the statistics of the others by an online update.

For each hour h with a ``_train`` file, the map of every *other* ``_train`` hour (``bc.fit(..., return_stats=True)``)
is updated with hour h's ``_train`` tracks at decay d (:func:`bayes_cliff.maps.update.update`): hour h then
weighs 1 and every other hour d, so d = 1 is (up to the stepwise-EM approximation) the all-day map and d -> 0 the
map of hour h alone. Each map is scored (:func:`bayes_cliff.maps.score.score`, mean log-likelihood per covered
moving observation [nats/obs]) on hour h's ``_test`` people (the same hour of the day, other people) and on the
next hour's (the prediction an online robot makes), next to the all-day map (a fit of every ``_train`` hour, which
also saw hour h). The ATC copy is one day, so "the same hour" is the same hour of that day, other people: with
more days the other hours would be other days' data for the same hour.

    python -m analysis.time_of_day [--decays 1 0.5 0.2 0.05] [--seed 0] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

DECAYS = (1.0, 0.5, 0.2, 0.05)


def conditioned_maps(train: dict, others: dict, decays, key, **fit_kw) -> dict:
    """{(h, d): CliffMap}: for each hour h of ``train`` ({hour: Trajectories}), the map of ``others[h]`` (the
    tracks of every other hour) updated with hour h at decay d; ``fit_kw`` go to ``bc.fit`` (e.g. ``resolution``,
    ``config``, a dict or TOML path). The maps keep statistics only (``[fit] keep_samples = 0``): a cell that kept
    its samples would not decay them, and here the decay is what weighs the other hours by d in every cell."""
    import copy

    import jax

    import bayes_cliff as bc
    from bayes_cliff import config as config_mod
    from bayes_cliff.maps.update import update

    cfg = copy.deepcopy(dict(config_mod.load(fit_kw.pop("config", None))))
    cfg["fit"] = {**cfg.get("fit", {}), "keep_samples": 0}
    out = {}
    for h in sorted(train):
        base = bc.fit(others[h], key=jax.random.fold_in(key, h), return_stats=True, progress=False, config=cfg,
                      **fit_kw)
        for d in decays:
            out[(h, float(d))] = update(base, train[h], decay=float(d), key=jax.random.fold_in(key, 1000 + h),
                                        config=cfg).map
    return out


def scores(maps: dict, all_day, test: dict) -> pd.DataFrame:
    """One row per (hour, map, scored on): ``loglik`` [nats/obs] and ``n_obs`` on hour h's ``_test`` people
    ("same") and the next hour's ("next", where there is one); the all-day map as decay NaN."""
    from bayes_cliff.maps.score import score

    rows = []
    hours = sorted({h for h, _ in maps})
    for h in hours:
        targets = {"same": h, "next": min((t for t in test if t > h), default=None)}
        cands = [("all day", np.nan, all_day)] + [("hour-conditioned", d, m) for (hh, d), m in maps.items() if hh == h]
        for on, th in targets.items():
            if th is None:
                continue
            for name, d, m in cands:
                s = score(m, test[th])
                rows.append({"hour": h, "test_hour": th, "scored_on": on, "map": name, "decay": d,
                             "loglik": s["loglik_mean"], "n_obs": s["n_obs"]})
    return pd.DataFrame(rows)


def summary(table: pd.DataFrame) -> pd.DataFrame:
    """Mean over hours of each map's score minus the all-day map's, per (scored_on, decay) [nats/obs], and the
    hours where the conditioned map is better."""
    base = table[table["map"] == "all day"].set_index(["hour", "scored_on"])["loglik"]
    cond = table[table["map"] == "hour-conditioned"].copy()
    at = list(zip(cond["hour"], cond["scored_on"], strict=True))
    cond["gain"] = cond["loglik"].to_numpy() - base.loc[at].to_numpy()
    return (cond.groupby(["scored_on", "decay"])["gain"]
            .agg(mean_gain="mean", min_gain="min", max_gain="max", hours_better=lambda g: int((g > 0).sum()),
                 hours="count").reset_index())


def _read_hours(atc: Path, hours) -> object:
    """The ``_train`` files of ``hours`` read together, so that a person crossing an hour is one track (the
    reader's rule for ATC's hourly files)."""
    import bayes_cliff as bc

    with tempfile.TemporaryDirectory() as tmp:
        for h in hours:
            (Path(tmp) / f"atc-1024-{h}_train.csv").symlink_to(atc / f"atc-1024-{h}_train.csv")
        return bc.read(str(Path(tmp) / "*.csv"), "atc-1hz")


def run(data_dir: Path, decays=DECAYS, seed: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The study on ATC (``data_dir``/atc): (per-hour table, summary)."""
    import jax

    import bayes_cliff as bc

    atc = Path(data_dir) / "atc"
    hour_of = lambda p: int(p.name.split("-")[2].split("_")[0])  # noqa: E731  atc-1024-H_train.csv
    hours = sorted(hour_of(p) for p in atc.glob("atc-1024-*_train.csv"))
    train = {h: bc.read(atc / f"atc-1024-{h}_train.csv", "atc-1hz") for h in hours}
    others = {h: _read_hours(atc, [o for o in hours if o != h]) for h in hours}
    test = {hour_of(p): bc.read(p, "atc-1hz") for p in atc.glob("atc-1024-*_test.csv")}
    key = jax.random.key(seed)
    all_day = bc.fit(_read_hours(atc, hours), key=key, progress=False)
    table = scores(conditioned_maps(train, others, decays, key), all_day, test)
    return table, summary(table)


def main(argv: list[str] | None = None) -> int:
    from bayes_cliff.data.paths import shared_data_dir

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--decays", type=float, nargs="+", default=list(DECAYS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", type=Path, default=None, help="folder holding atc/ (default: ../shared/data)")
    p.add_argument("--out", type=Path, default=None, help="write time_of_day.csv and time_of_day_summary.csv here")
    a = p.parse_args(argv)
    table, summ = run(a.data or shared_data_dir(), tuple(a.decays), a.seed)
    print(table.to_string(index=False))
    print(summ.to_string(index=False))
    if a.out is not None:
        from bayes_cliff.atomic import atomic_path

        a.out.mkdir(parents=True, exist_ok=True)
        for frame, name in ((table, "time_of_day.csv"), (summ, "time_of_day_summary.csv")):
            with atomic_path(a.out / name) as tmp:
                frame.to_csv(tmp, index=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
