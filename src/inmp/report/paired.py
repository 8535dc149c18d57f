"""Two closed-loop evaluation records paired on their common episodes.

``closed_loop.compare_modes=true`` pairs f_I with f_NI inside one run. Every other comparison a
researcher makes (two checkpoints, two ``inference.*`` settings, a fix against its baseline) is
two ``python -m inmp.evaluate`` runs on the same seeds; this pairs their ``eval*.json`` records
episode by episode, keyed by (world config, seed), so that a difference of a few episodes is
tested as a paired difference (exact McNemar, paired bootstrap) rather than read off two
overlapping Wilson intervals.

    python -m inmp.report.paired A.json[,A2.json ...] B.json[,B2.json ...] [--common]
        [--labels A B] [--json OUT.json]

Each side may be several records (comma-separated, e.g. seeds 30000-30039 and 40000-40039 of
one checkpoint): their episodes are concatenated, and an episode that appears twice on one side
is an error. Both sides must hold the same episodes unless ``--common`` restricts the pairing
to the episodes they share (the count left out is printed).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from inmp.closed_loop.compare import closed_loop_metrics, paired_result

EpisodeKey = tuple[str, int]


def load_episodes(paths: list[str | Path]) -> tuple[list[dict], list[dict]]:
    """(episodes, headers) of one side: the concatenated episode records of completed,
    unpaired ``inmp.evaluate`` records; a header per file with its path, ckpt, perception,
    planner mode and inference knobs (what tells the two sides apart)."""
    episodes, headers = [], []
    for path in map(Path, paths):
        try:
            rec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a readable evaluation record ({exc})") from exc
        if rec.get("status") != "completed":
            raise ValueError(
                f"{path}: status {rec.get('status')!r} ({rec.get('error')}); pair only "
                "completed evaluations (rerun python -m inmp.evaluate)"
            )
        if rec.get("arms"):
            raise ValueError(
                f"{path} is already a paired record (closed_loop.compare_modes=true): its "
                "'paired' field holds the comparison; pair two unpaired evaluations here"
            )
        if not rec.get("episodes"):
            raise ValueError(f"{path} has no closed-loop episodes; evaluate with eval=closed_loop")
        episodes += rec["episodes"]
        cfg = rec.get("config") or {}
        headers.append(
            {
                "path": str(path),
                "ckpt": rec.get("ckpt"),
                "perception": rec.get("perception"),
                "planner_mode": rec.get("planner_mode"),
                "inference": cfg.get("inference") or {},
            }
        )
    return episodes, headers


def _key(episode: dict) -> EpisodeKey:
    """An episode's identity: its full world config and its seed."""
    return json.dumps(episode["world"], sort_keys=True, default=str), int(episode["seed"])


def _by_key(episodes: list[dict], side: str) -> dict[EpisodeKey, dict]:
    out: dict[EpisodeKey, dict] = {}
    for e in episodes:
        k = _key(e)
        if k in out:
            raise ValueError(
                f"side {side} holds seed {k[1]} of scenario {e.get('scenario')!r} twice; pass "
                "each evaluation once"
            )
        out[k] = e
    return out


def pair_episodes(
    a: list[dict], b: list[dict], labels: tuple[str, str] = ("A", "B"), common: bool = False
) -> dict:
    """Pair episode lists ``a`` and ``b`` by (world, seed) in ``a``'s order.

    Returns {"paired": ``paired_result`` (McNemar b = only A succeeded, c = only B),
    "arms": {label: ``closed_loop_metrics``}, "n_left_out": {label: episodes without a
    partner}}. Raises ValueError when the sides differ and ``common`` is False, or when they
    share no episode."""
    ka, kb = _by_key(a, labels[0]), _by_key(b, labels[1])
    only_a, only_b = [k for k in ka if k not in kb], [k for k in kb if k not in ka]
    if (only_a or only_b) and not common:
        raise ValueError(
            f"the two sides hold different episodes: {len(only_a)} only in {labels[0]} "
            f"(seeds {sorted(s for _, s in only_a)[:5]} ...), {len(only_b)} only in "
            f"{labels[1]} (seeds {sorted(s for _, s in only_b)[:5]} ...); evaluate the same "
            "closed_loop.seed_start / episodes / scenarios, or pass --common"
        )
    keys = [k for k in ka if k in kb]
    if not keys:
        raise ValueError("the two sides share no episode (same seeds and world configs)")
    arms = {labels[0]: [ka[k] for k in keys], labels[1]: [kb[k] for k in keys]}
    return {
        "paired": paired_result(arms, [s for _, s in keys]),
        "arms": {label: closed_loop_metrics(eps) for label, eps in arms.items()},
        "n_left_out": {labels[0]: len(only_a), labels[1]: len(only_b)},
    }


def format_report(res: dict, headers: dict[str, list[dict]]) -> str:
    """A plain-text report: what each side is, its SR (Wilson 95 %) and failure rates, and
    the paired test."""
    p = res["paired"]
    lines = []
    for label, hs in headers.items():
        for h in hs:
            lines.append(
                f"{label}: {h['path']}  ckpt={h['ckpt']}  perception={h['perception']}  "
                f"planner_mode={h['planner_mode']}  inference={h['inference']}"
            )
    lines.append(f"episodes paired: {p['n']}  (left out: {res['n_left_out']})")
    lines.append(f"{'':>8} {'SR':>6} {'95 % Wilson':>15} {'coll':>6} {'offroad':>8} {'timeout':>8}")
    for label, m in res["arms"].items():
        lines.append(
            f"{label:>8} {m['SR']:6.3f} [{m['SR_lo']:.3f}, {m['SR_hi']:.3f}] "
            f"{m['collision_rate']:6.3f} {m['offroad_rate']:8.3f} {m['timeout_rate']:8.3f}"
        )
    lines.append(
        f"SR {p['A']} - {p['B']} = {p['SR_diff']:+.3f}  paired bootstrap 95 % "
        f"[{p['SR_diff_lo']:+.3f}, {p['SR_diff_hi']:+.3f}]"
    )
    lines.append(
        f"discordant: only {p['A']} {p['b']}, only {p['B']} {p['c']}  "
        f"(both {p['both']}, neither {p['neither']});  exact McNemar p = {p['p_value']:.4f}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    """The CLI: print the report (and write ``--json``); returns ``pair_episodes``' result."""
    ap = argparse.ArgumentParser(prog="python -m inmp.report.paired", description=__doc__)
    ap.add_argument("a", help="side A: eval json(s), comma-separated")
    ap.add_argument("b", help="side B: eval json(s), comma-separated")
    ap.add_argument("--labels", nargs=2, default=("A", "B"), metavar=("A", "B"))
    ap.add_argument("--common", action="store_true", help="pair only the shared episodes")
    ap.add_argument("--json", help="also write the result to this file")
    args = ap.parse_args(argv)
    labels = tuple(args.labels)
    if labels[0] == labels[1]:
        ap.error(f"--labels must differ, got {labels[0]} twice")
    try:
        (ea, ha), (eb, hb) = (load_episodes(s.split(",")) for s in (args.a, args.b))
        res = pair_episodes(ea, eb, labels, args.common)
    except ValueError as exc:
        ap.exit(2, f"python -m inmp.report.paired: error: {exc}\n")
    headers = {labels[0]: ha, labels[1]: hb}
    print(format_report(res, headers))
    if args.json:
        Path(args.json).write_text(json.dumps({**res, "headers": headers}, indent=1))
    return res


if __name__ == "__main__":
    main()
