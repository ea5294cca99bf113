"""Statistics of a built benchmark and scene lookup by token."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from r2se.bench.build import load_manifest
from r2se.data.io import load_bulk
from r2se.data.scene import Scene


def find_scene(out: str | Path, token: str) -> Scene:
    """The scene with ``token`` in a built benchmark (the token names family and episode seed)."""
    man = load_manifest(out)
    parts = token.rsplit("_", 2)
    seed = int(parts[1]) if len(parts) == 3 and parts[1].isdigit() else None
    shards = man["shards"]
    likely = [s for s in shards if seed is not None and seed in s.get("seeds", []) and s["family"] == parts[0]]
    for sh in likely + [s for s in shards if s not in likely]:
        for scene in load_bulk(Path(out) / sh["path"]):
            if scene.token == token:
                return scene
    raise KeyError(f"{out}: no scene with token {token!r} (tokens look like 'merge_2000007_0025'; "
                   f"`r2se data stats {out}` lists the families and splits)")


def benchmark_stats(out: str | Path) -> dict:
    """Scenario mix, agents per scene, ego speeds, hard-case share and expert PDMS per family."""
    man = load_manifest(out)
    per: dict = defaultdict(lambda: defaultdict(list))
    for sh in man["shards"]:
        for s in load_bulk(Path(out) / sh["path"]):
            meta = s.meta or {}
            key = (sh["split"], meta.get("family", sh["family"]))
            i0 = s.ego.index_t0
            per[key]["agents"].append(len(s.agents))
            per[key]["speed"].append(float(s.ego.vx[i0]))
            per[key]["hard"].append(bool(meta.get("hard")))
            per[key]["crash"].append(bool(meta.get("expert_crashed")))
            sc = meta.get("expert_scores")
            if sc:
                for k, v in sc.items():
                    per[key][k].append(v)
    splits = sorted({k[0] for k in per}, key=["train", "val", "test"].index)
    families = sorted({k[1] for k in per})
    res: dict = {"benchmark": str(out), "preset": man["preset"], "seed": man["seed"], "scenes": {}, "expert_pdms": {},
                 "expert_pdms_per_family": {}, "families": {}, "hard_share": {}, "hard_scenes": {}}
    for split in splits:
        rows = [per[(split, f)] for f in families if (split, f) in per]
        n = sum(len(r["agents"]) for r in rows)
        res["scenes"][split] = n
        pd = [v for r in rows for v in r.get("PDMS", [])]
        res["expert_pdms"][split] = round(float(np.mean(pd)), 4) if pd else None
        hard = [v for r in rows for v in r["hard"]]
        res["hard_scenes"][split] = int(np.sum(hard))
        res["hard_share"][split] = round(float(np.mean(hard)), 4) if hard else 0.0
        res["expert_pdms_per_family"][split] = {
            f: round(float(np.mean(per[(split, f)]["PDMS"])), 4) for f in families if per[(split, f)].get("PDMS")}
    for f in families:
        rows = [per[(s, f)] for s in splits if (s, f) in per]
        agents = [v for r in rows for v in r["agents"]]
        speed = [v for r in rows for v in r["speed"]]
        res["families"][f] = {
            "scenes": {s: len(per[(s, f)]["agents"]) for s in splits if (s, f) in per},
            "agents_mean": round(float(np.mean(agents)), 2), "agents_max": int(np.max(agents)),
            "speed_mps": {q: round(float(np.percentile(speed, p)), 2) for q, p in (("p10", 10), ("p50", 50), ("p90", 90))},
            "hard_share": round(float(np.mean([v for r in rows for v in r["hard"]])), 4),
            "expert_crash_share": round(float(np.mean([v for r in rows for v in r["crash"]])), 4),
            "expert": {k: round(float(np.mean([v for r in rows for v in r.get(k, [])])), 4)
                       for k in ("NC", "DAC", "TTC", "EP", "C", "PDMS") if any(r.get(k) for r in rows)},
        }
    return res


def format_stats(st: dict) -> str:
    lines = [f"benchmark {st['benchmark']} (preset {st['preset']}, seed {st['seed']})", ""]
    lines.append("split   scenes  hard  expert PDMS")
    for split, n in st["scenes"].items():
        pd = st["expert_pdms"][split]
        lines.append(f"{split:<7} {n:>6} {st['hard_scenes'][split]:>5}  {pd * 100 if pd is not None else float('nan'):6.1f}")
    if "test" in st["expert_pdms_per_family"]:
        fam = st["expert_pdms_per_family"]["test"]
        lines += ["", "expert PDMS on the test split: " + ", ".join(f"{f} {100 * v:.1f}" for f, v in fam.items())
                  + f"; overall {100 * st['expert_pdms']['test']:.1f}"]
    lines += ["", "all splits:", "family        scenes(train/val/test)  agents(mean/max)  speed p10/p50/p90 [m/s]  hard  crash"
              "   NC   DAC   TTC    EP     C  PDMS"]
    for f, d in st["families"].items():
        sc = "/".join(str(d["scenes"].get(s, 0)) for s in ("train", "val", "test"))
        sp = d["speed_mps"]
        e = d["expert"]
        lines.append(f"{f:<13} {sc:>22}  {d['agents_mean']:>7.1f}/{d['agents_max']:<4}    "
                     f"{sp['p10']:>5.1f}/{sp['p50']:>5.1f}/{sp['p90']:>5.1f}          {d['hard_share']:>5.2f} "
                     f"{d['expert_crash_share']:>5.2f} " + " ".join(f"{100 * e.get(k, float('nan')):5.1f}"
                                                                     for k in ("NC", "DAC", "TTC", "EP", "C", "PDMS")))
    return "\n".join(lines)
