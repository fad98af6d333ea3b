"""The per-profile table of docs/sensor-profiles.md, from the JSON the three commands write.

For each PROFILE (in DIR, default out/profiles):

    python -m calibration.evaluate --sessions 10 --sensor PROFILE --out DIR/cal_PROFILE.json
    movin evaluate --bvh CLIPS --no-baseline --max-frames 200 --sensor PROFILE --json DIR/eval_PROFILE.json
    movin bench --sensor PROFILE --frames 300 --rate 0 --json DIR/bench_PROFILE_ROUND.json

then `python scripts/sensor_profiles_table.py [DIR]` prints one markdown row per profile. The
bench column is the median per-frame time of each round (the rounds run the profiles in turn, so
a busy machine shows up in every row of a round).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from formats.profiles import PROFILES

TARGETS = {"normal_deg": 0.5, "height_cm": 1.0, "precision": 0.98, "recall": 0.95, "mjpe_ratio": 1.25, "bench_ms": 5.0}


def _load(path: Path):
    return json.loads(path.read_text()) if path.exists() else None


def rows(folder: Path) -> list[dict]:
    out = []
    mlx_mjpe = None
    for name, profile in PROFILES.items():
        cal, ev = _load(folder / f"cal_{name}.json"), _load(folder / f"eval_{name}.json")
        benches = [b for b in (_load(p) for p in sorted(folder.glob(f"bench_{name}_*.json"))) if b]
        if cal is None and ev is None and not benches:
            continue
        row = {"profile": name, "pattern": profile.pattern, "rate_hz": profile.rate_hz,
               "rays": profile.returns_per_frame}
        if cal is not None:
            s = cal["summary"]
            row.update(normal_deg=s["normal_deg_max"], height_cm=s["height_cm_max_abs"], precision=s["precision"],
                       recall=s["recall"], recall_min=s["recall_min"], sessions=s["sessions"],
                       frames_2_5m=s["frames_2_5m"], person_points=sum(r.get("person_points", 0) * r.get(
                           "frames_2_5m", 0) for r in cal["sessions"]) / max(s["frames_2_5m"], 1))
        if ev is not None:
            main = ev["rows"]["MOVIN (ours)"]
            row.update(mjpe=main["joint_pos_cm"], clips=len(ev["clips"]), frames=main.get("frames_total"))
            if name == "mlx":
                mlx_mjpe = main["joint_pos_cm"]
        if benches:
            row["bench_ms"] = [b["stages_ms"]["whole_frame"]["p50"] for b in benches]
            row["returns"] = benches[0].get("returns_per_frame")
        out.append(row)
    for row in out:
        if mlx_mjpe and "mjpe" in row:
            row["mjpe_ratio"] = row["mjpe"] / mlx_mjpe
    return out


def markdown(table: list[dict]) -> str:
    head = ("| profile | pattern, rate | floor normal ° (max) | height cm (max) | precision % | recall % (worst) "
            "| person points | MJPE cm (× mlx) | bench ms p50 |")
    lines = [head, "|" + "---|" * 9]
    for r in table:
        def f(key, fmt, scale=1.0, r=r):
            return fmt.format(r[key] * scale) if key in r else "-"
        bench = " / ".join(f"{v:.2f}" for v in r.get("bench_ms", [])) or "-"
        lines.append(
            f"| `{r['profile']}` | {r['pattern']}, {r['rate_hz']:g} Hz | {f('normal_deg', '{:.3f}')} | "
            f"{f('height_cm', '{:.2f}')} | {f('precision', '{:.2f}', 100)} | {f('recall', '{:.2f}', 100)} "
            f"({f('recall_min', '{:.1f}', 100)}) | {f('person_points', '{:.0f}')} | {f('mjpe', '{:.2f}')} "
            f"({f('mjpe_ratio', '{:.2f}')}) | {bench} |"
        )
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    folder = Path(argv[0]) if argv else Path("out/profiles")
    table = rows(folder)
    if not table:
        print(f"no results in {folder}", file=sys.stderr)
        return 1
    print(markdown(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
