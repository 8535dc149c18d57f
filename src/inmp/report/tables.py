"""The paper's Tables 1-4 (§4) from a runs DataFrame (``inmp.report.results.collect``), ours
beside the paper's.

Every table keeps the paper's rows in the paper's order, whether or not we have runs for them
(ours are then NaN with ``n`` = 0), plus rows of ours the paper lacks (the constant-velocity
floors in Table 2; Ego-MLP and the expert / lane-keeping references of ``inmp.evaluate`` in
Table 3 when present). Two tables are ours only (``inmp.lit.evaluation`` defines their keys):
Table 2b, each model's L2 at 4 s beside its floors (constant velocity from the same detections
and from GT state, best and random candidate) on matched detections and with GT actors, and
the planning table, plan L2 at 4 s beside the ego's floors and the GT-actor plan. For each
metric M the columns are:

- ``M``: our mean over the completed runs of the row (one run per seed),
- ``M ±95%``: half-width of the 95 % Student-t interval over those runs (NaN for n < 2),
- closed-loop rates over episodes (Tables 3-4) instead: ``SR`` pooled over the episodes of all
  seeds (successes / episodes) with its 95 % Wilson interval ``SR 95% lo`` / ``SR 95% hi``;
  ``RL`` the pooled route time / driving time with a 95 % percentile bootstrap over episodes
  (``RL_episodes`` of ``inmp.report.results``; NaN where a run's eval.json lacks its episodes);
  ``n (seeds x episodes)`` says what was pooled. A t-interval over 2-3 seed means of a rate
  was meaningless ("12.50 ± 158.83"),
- ``M [paper, nuScenes]`` / ``M [paper, CARLA]``: the published number. The paper's numbers were
  measured on nuScenes (Tables 1-2) and CARLA (Tables 3-4); ours on whatever data the runs used
  (by default the embedded world), so they are a reference, not a like-for-like comparison.

Units follow the paper: AP, mAP, SR and RL in percent (the records hold fractions, so ours are
multiplied by 100), L2 / minMSD in metres, Time in seconds per planning step.

Runs and rows: a run counts for the row of its experiment. Table 4's (a) and (e) are the same
configs as INMP-S-ND and INMP-S (the paper's numbers coincide), so runs of ``+ablation=a`` / ``e``
also count for those rows in Tables 1-3 and plain ``inmp_s_nd`` / ``inmp_s`` runs count for
(a) / (e); the variants (b)-(d) appear in Table 4 only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import pandas as pd

from inmp.report.stats import mean_ci, pooled_rate, pooled_ratio_bootstrap

PAPER_NAMES = {
    "inmp_t": "INMP-T",
    "inmp_s": "INMP-S",
    "inmp_s_nd": "INMP-S-ND",
    "ninmp_s": "NINMP-S",
    "cil": "CIL",
    "vtp": "VTP",
    "ego_mlp": "Ego-MLP",
}
# Table 4 variant -> the Tables 1-3 experiment with the same config.
VARIANT_EXPERIMENT = {"a": "inmp_s_nd", "e": "inmp_s"}
# Table 4 loss toggles (L_DO, L_DP, L_DF) of each variant, as in conf/ablation/*.yaml.
VARIANT_TOGGLES = {
    "a": (False, False, False),
    "b": (True, True, False),
    "c": (True, False, True),
    "d": (False, True, True),
    "e": (True, True, True),
}
CHECK, DASH = "\u2713", "\u2013"
# The INMP rows (Tables 1-2): the models with detections and predicted actors.
INMP = ("inmp_s_nd", "inmp_s", "inmp_t")


@dataclass(frozen=True)
class Metric:
    """One table column: ``key`` in the runs DataFrame, printed as ``label``, times ``scale``.

    interval: ``t`` (mean over runs, Student-t), ``rate`` (pooled over the runs' ``episodes``,
    Wilson) or ``ratio`` (pooled per-episode pairs of column ``<key>_episodes``, bootstrap)."""

    key: str
    label: str
    scale: float = 1.0
    in_paper: bool = True  # False: ours only (no paper column), e.g. a looser AP threshold
    interval: str = "t"


@dataclass(frozen=True)
class Row:
    """One table row: the runs it pools (experiments, Table 4 variants) and the paper's numbers."""

    name: str
    experiments: tuple[str, ...] = ()
    variants: tuple[str, ...] = ()
    paper: tuple[float, ...] | None = None
    fields: tuple[tuple[str, str], ...] = ()
    only_if_present: bool = False


def completed(df: pd.DataFrame) -> pd.DataFrame:
    """The runs that finished, each training config and seed once (failed jobs are in
    ``failures``, never averaged; ``duplicate_of`` marks the repeats)."""
    if not len(df):
        return df
    keep = df["status"] == "completed"
    if "duplicate_of" in df:
        keep &= df["duplicate_of"].isna()
    return df[keep]


def select_runs(df: pd.DataFrame, row: Row) -> pd.DataFrame:
    """Completed runs of ``row``: its experiments without a Table 4 variant (or with the variant
    of the same config), plus runs of its variants."""
    df = completed(df)
    if not len(df):
        return df
    variant = df["variant"]
    same_cfg = variant.isna() | variant.map(lambda v: VARIANT_EXPERIMENT.get(v)).eq(
        df["experiment"]
    )
    by_exp = df["experiment"].isin(row.experiments) & same_cfg
    return df[by_exp | variant.isin(row.variants)]


def build_table(
    df: pd.DataFrame, rows: list[Row], metrics: list[Metric], paper_label: str
) -> pd.DataFrame:
    """One paper table: per row ``n`` (runs with any of the metrics) and, per metric, mean,
    ±95 % and the paper's value."""
    out = []
    for row in rows:
        runs = select_runs(df, row)
        if row.only_if_present and not len(runs):
            continue
        cols = runs.reindex(columns=[m.key for m in metrics]).apply(pd.to_numeric, errors="coerce")
        # n: the runs that measured something here (a run without closed-loop eval is not one)
        rec: dict = {
            "Approach": row.name,
            **dict(row.fields),
            "n": int(cols.notna().any(axis=1).sum()),
        }
        if row.paper is not None and len(row.paper) != sum(m.in_paper for m in metrics):
            raise ValueError(
                f"{row.name}: {len(row.paper)} paper numbers for "
                f"{[m.label for m in metrics if m.in_paper]}"
            )
        paper = iter(row.paper or ())
        if any(m.interval != "t" for m in metrics):
            rec["n (seeds x episodes)"] = _seeds_x_episodes(runs, cols)
        for m in metrics:
            if m.interval == "t":
                mean, half, _ = mean_ci(cols[m.key])
                rec[m.label] = mean * m.scale
                rec[f"{m.label} ±95%"] = half * m.scale
            else:
                value, lo, hi = _pooled(runs, cols, m)
                rec[m.label], rec[f"{m.label} 95% lo"], rec[f"{m.label} 95% hi"] = (
                    value * m.scale,
                    lo * m.scale,
                    hi * m.scale,
                )
            if m.in_paper:
                rec[f"{m.label} [paper, {paper_label}]"] = next(paper, math.nan)
        out.append(rec)
    return pd.DataFrame(out).set_index("Approach")


def _pooled(runs: pd.DataFrame, cols: pd.DataFrame, m: Metric) -> tuple[float, float, float]:
    """(value, lo, hi) of a ``rate`` / ``ratio`` metric over the runs that measured it."""
    measured = cols[m.key].notna()
    if m.interval == "rate":
        episodes = runs["episodes"] if "episodes" in runs else pd.Series(math.nan, index=runs.index)
        return pooled_rate(cols[m.key][measured], episodes[measured])[:3]
    if m.interval == "ratio":
        per_run = runs.get(f"{m.key}_episodes", pd.Series(None, index=runs.index, dtype=object))
        value, lo, hi, _ = pooled_ratio_bootstrap(per_run[measured])
        if math.isnan(value):  # no per-episode data: the mean over runs, no interval
            return mean_ci(cols[m.key])[0], math.nan, math.nan
        return value, lo, hi
    raise ValueError(f"Metric {m.key}: interval={m.interval!r} must be t, rate or ratio")


def _seeds_x_episodes(runs: pd.DataFrame, cols: pd.DataFrame) -> str:
    """``"3 x 20"`` (seeds x episodes each), ``"3 seeds, 55 episodes"`` if they differ, ``"0"``."""
    measured = cols.notna().any(axis=1)
    eps = (
        pd.to_numeric(runs["episodes"], errors="coerce")[measured]
        if "episodes" in runs
        else pd.Series(dtype=float)
    )
    seeds = int(measured.sum())
    if not seeds:
        return "0"
    if eps.isna().any() or not len(eps):
        return f"{seeds} seeds, episodes unknown"
    if eps.nunique() == 1:
        return f"{seeds} x {int(eps.iloc[0])}"
    return f"{seeds} seeds, {int(eps.sum())} episodes"


def _ours(*exps: str, paper: tuple, **kw) -> list[Row]:
    return [
        Row(
            PAPER_NAMES[e],
            experiments=(e,),
            variants=tuple(v for v, x in VARIANT_EXPERIMENT.items() if x == e),
            paper=p,
            **kw,
        )
        for e, p in zip(exps, paper)
    ]


def table1_detection(df: pd.DataFrame) -> pd.DataFrame:
    """Table 1: AP_vehicle, AP_pedestrian, mAP at 1 m (%), paper's numbers on nuScenes; plus our
    vehicle AP at 2 m and 4 m (the paper reports 1 m only), which short runs reach first."""
    rows = [
        Row("MonoDIS", paper=(45.67, 36.70, 41.19)),
        Row("CenterNet", paper=(52.06, 37.85, 44.96)),
        Row("FCOS3D", paper=(51.34, 39.21, 45.28)),
    ]
    rows += _ours(
        "inmp_s_nd",
        "inmp_s",
        "inmp_t",
        paper=((49.79, 38.95, 44.37), (52.58, 40.63, 46.61), (53.81, 40.34, 47.08)),
    )
    metrics = [
        Metric("AP_vehicle@1.0", "AP_vehicle (%)", 100.0),
        Metric("AP_pedestrian@1.0", "AP_pedestrian (%)", 100.0),
        Metric("mAP@1.0", "mAP (%)", 100.0),
        Metric("AP_vehicle@2.0", "AP_vehicle@2m (%)", 100.0, in_paper=False),
        Metric("AP_vehicle@4.0", "AP_vehicle@4m (%)", 100.0, in_paper=False),
    ]
    return build_table(df, rows, metrics, "nuScenes")


def table2_prediction(df: pd.DataFrame) -> pd.DataFrame:
    """Table 2: L2 at 4 s and minMSD (m), paper's numbers on nuScenes, plus our two
    constant-velocity floors on the same matched agents, each pooled over the runs of the three
    INMP rows (no samples, hence no minMSD): from the same detections' boxes (``cv_L2``) and from
    the matched GT agents' own state (``cv_gt_L2@4.0s``). Per model, with the candidate floors
    and the GT-actor set: Table 2b."""
    lidar, vision = (("Type", "LiDAR-based"),), (("Type", "Vision-based"),)
    rows = [
        Row("NMP", paper=(2.36, 3.22), fields=lidar),
        Row("ESP", paper=(2.15, 2.93), fields=lidar),
        Row("DSDNet", paper=(2.04, 2.65), fields=lidar),
    ]
    rows += _ours(
        "inmp_s_nd",
        "inmp_s",
        "inmp_t",
        paper=((2.29, 3.10), (2.07, 2.68), (1.95, 2.59)),
        fields=vision,
    )
    metrics = [Metric("L2", "L2 (m)"), Metric("minMSD", "minMSD (m)")]
    table = build_table(df, rows, metrics, "nuScenes")
    floors = []
    for name, key, kind in (
        ("Constant velocity (floor)", "cv_L2", "their detections"),
        ("Constant velocity from GT (floor)", "cv_gt_L2@4.0s", "their GT state"),
    ):
        floor = Row(
            name,
            experiments=INMP,
            variants=tuple(VARIANT_EXPERIMENT),
            fields=(("Type", f"ours, same agents: CV of {kind}"),),
        )
        floors.append(
            build_table(
                df.drop(columns=["L2", "minMSD"], errors="ignore").rename(columns={key: "L2"}),
                [floor],
                metrics,
                "nuScenes",
            )
        )
    return pd.concat([table, *floors])


# Table 2b: per prediction set, the key of each column (None: not measured on that set).
FLOOR_COLUMNS = (
    "Model L2 (m)",
    "CV from detections (m)",
    "CV from GT (m)",
    "Best candidate (m)",
    "Random candidate (m)",
    "Agents",
)
FLOOR_KEYS = {
    "matched detections": (
        "L2",
        "cv_L2",
        "cv_gt_L2@4.0s",
        "best_cand_L2@4.0s",
        "random_cand_L2@4.0s",
        "L2_agents",
    ),
    "GT actors": (
        "gt_actor_L2@4.0s",
        None,
        "gt_actor_cv_gt_L2@4.0s",
        "gt_actor_best_cand_L2@4.0s",
        "gt_actor_random_cand_L2@4.0s",
        "gt_actor_L2_agents",
    ),
}
_NOT_MEASURED = "_not_measured"


def table2b_prediction_floors(df: pd.DataFrame) -> pd.DataFrame:
    """Table 2b (ours): each INMP model's prediction L2 at 4 s (m) beside its floors, on two
    agent sets: the matched detections of Table 2, and the GT actors (the same network planning
    against the GT agents' exact present state). ``Agents``: agents scored per run."""
    parts = []
    for actors, keys in FLOOR_KEYS.items():
        rows = [
            replace(r, name=f"{r.name} ({actors})", paper=None, fields=(("Actors", actors),))
            for r in _ours(*INMP, paper=(None,) * len(INMP))
        ]
        metrics = [
            Metric(k or _NOT_MEASURED, label, in_paper=False)
            for k, label in zip(keys, FLOOR_COLUMNS)
        ]
        parts.append(build_table(df, rows, metrics, "nuScenes"))
    # each model's two sets side by side
    return pd.concat([pd.concat([p.iloc[[i]] for p in parts]) for i in range(len(INMP))])


def table_planning(df: pd.DataFrame) -> pd.DataFrame:
    """Open-loop planning (ours): plan L2 at 4 s to the expert (m) beside its floors: the plan of
    the same network with GT actors, the ego's constant velocity, and the best and a random of
    the ego's candidates (the sampler's ceiling and a no-skill scorer). Baselines have no
    candidates (their floors are NaN) and appear when present."""
    rows = [replace(r, paper=None) for r in _ours("ninmp_s", *INMP, paper=(None,) * 4)]
    rows += [
        Row(PAPER_NAMES[e], experiments=(e,), only_if_present=True)
        for e in ("cil", "vtp", "ego_mlp")
    ]
    metrics = [
        Metric("plan_L2@4.0s", "Plan L2 (m)", in_paper=False),
        Metric("gt_actor_plan_L2@4.0s", "Plan L2, GT actors (m)", in_paper=False),
        Metric("ego_cv_L2@4.0s", "Ego CV (m)", in_paper=False),
        Metric("ego_best_cand_L2@4.0s", "Best ego candidate (m)", in_paper=False),
        Metric("ego_random_cand_L2@4.0s", "Random ego candidate (m)", in_paper=False),
    ]
    return build_table(df, rows, metrics, "")


def table3_closed_loop(df: pd.DataFrame) -> pd.DataFrame:
    """Table 3: SR, RL (%) and Time (s, median per planning step), paper's numbers in CARLA
    (their Time on an RTX 2080 Ti)."""
    rows = _ours(
        "cil",
        "vtp",
        "ninmp_s",
        "inmp_s_nd",
        "inmp_s",
        "inmp_t",
        paper=(
            (60.72, 82.97, 0.07),
            (76.11, 80.89, 0.08),
            (80.94, 82.31, 0.05),
            (81.39, 85.63, 0.06),
            (91.28, 93.96, 0.06),
            (92.33, 95.20, 0.21),
        ),
    )
    rows.append(Row(PAPER_NAMES["ego_mlp"], experiments=("ego_mlp",), only_if_present=True))
    # inmp.evaluate's closed-loop references (ckpt=expert | expert_ni | lane_keep), ours only
    rows += [
        Row(name, experiments=(exp,), only_if_present=True)
        for exp, name in (
            ("expert", "Expert (privileged)"),
            ("expert_ni", "Expert, non-interactive (privileged)"),
            ("lane_keep", "Lane keeping"),
        )
    ]
    metrics = [
        Metric("SR", "SR (%)", 100.0, interval="rate"),
        Metric("RL", "RL (%)", 100.0, interval="ratio"),
        Metric("time_median", "Time (s)"),
    ]
    return build_table(df, rows, metrics, "CARLA")


def table4_ablation(df: pd.DataFrame) -> pd.DataFrame:
    """Table 4: INMP-S with distillation terms off, SR (%), paper's numbers in CARLA."""
    paper = {"a": 81.39, "b": 89.61, "c": 83.39, "d": 87.83, "e": 91.28}
    rows = []
    for v, toggles in VARIANT_TOGGLES.items():
        marks = tuple(
            (name, CHECK if on else DASH) for name, on in zip(("L_DO", "L_DP", "L_DF"), toggles)
        )
        exps = tuple(e for w, e in VARIANT_EXPERIMENT.items() if w == v)
        rows.append(
            Row(f"({v}) INMP-S", experiments=exps, variants=(v,), paper=(paper[v],), fields=marks)
        )
    return build_table(df, rows, [Metric("SR", "SR (%)", 100.0, interval="rate")], "CARLA")


TABLES = {
    "1": table1_detection,
    "2": table2_prediction,
    "2b": table2b_prediction_floors,
    "plan": table_planning,
    "3": table3_closed_loop,
    "4": table4_ablation,
}
TITLES = {
    "1": "Table 1: object detection (AP at 1 m)",
    "2": "Table 2: trajectory prediction",
    "2b": "Table 2b: prediction L2 at 4 s and its floors (ours)",
    "plan": "Open-loop planning: plan L2 at 4 s and its floors (ours)",
    "3": "Table 3: closed-loop driving",
    "4": "Table 4: distillation ablation (closed loop)",
}


def to_markdown(table: pd.DataFrame, digits: int = 2) -> str:
    """A GitHub-markdown rendering (no ``tabulate`` needed); NaN prints as an empty cell."""
    t = table.reset_index()

    def cell(v) -> str:
        if isinstance(v, float):
            return "" if math.isnan(v) else f"{v:.{digits}f}"
        return str(v)

    lines = ["| " + " | ".join(map(str, t.columns)) + " |", "|" + "---|" * len(t.columns)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in t.itertuples(index=False)]
    return "\n".join(lines)
