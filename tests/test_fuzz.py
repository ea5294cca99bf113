"""Fuzzing every file r2se reads: >= 1,000 seeded mutations of scene files, candidate arrays, bulk
shards and run configs. Each must end in success or one clean error (exit 2), never a traceback or an
"internal error", and every accepted input must give scores in [0, 1].

The mutations are structural (a field deleted, retyped, set to NaN / 1e30 / a huge integer / a string,
a list emptied or nested too deep, a token that is a path) and textual (the file truncated, a byte
flipped), drawn from one seed so that a failure reproduces.
"""

from __future__ import annotations

import copy
import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from r2se.cli import main
from tests.conftest import PARITY_FILES

SEED = 20261218
N_SCENES, N_CANDIDATES, N_SHARDS, N_CONFIGS = 330, 300, 220, 200  # 1,050 inputs

WEIRD = [None, "", "x", True, -1, 0, 1e30, -1e30, 10 ** 400, float("nan"), float("inf"), [], [[]], {}, [1, "a"],
         "../../escape", "/abs/path", [[1e30, 0.0]] * 3, list(range(3)), 3.5]


def _nodes(obj, path=()):
    """Every (path, value) of a JSON tree."""
    yield path, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _nodes(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:6]):  # the first few items of long lists are enough
            yield from _nodes(v, path + (i,))


def _set(obj, path, value):
    if not path:
        return value
    node = obj
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return obj


def _delete(obj, path):
    node = obj
    for p in path[:-1]:
        node = node[p]
    del node[path[-1]]
    return obj


def mutate_json(obj, rng: np.random.Generator):
    """One structural mutation of a JSON tree (a deep copy)."""
    obj = copy.deepcopy(obj)
    nodes = list(_nodes(obj))
    path, value = nodes[int(rng.integers(len(nodes)))]
    op = int(rng.integers(7))
    if op == 0 and path:
        return _delete(obj, path)
    if op == 1:
        return _set(obj, path, WEIRD[int(rng.integers(len(WEIRD)))])
    if op == 2 and isinstance(value, (int, float)) and not isinstance(value, bool):
        return _set(obj, path, value * float(rng.choice([-1, 1e6, 1e30, 0.0])))
    if op == 3 and isinstance(value, list):
        return _set(obj, path, value[: int(rng.integers(len(value) + 1))])
    if op == 4:
        deep = 0.0
        for _ in range(int(rng.choice([5, 500]))):  # deeper: see deep_text
            deep = [deep]
        return _set(obj, path, deep)
    if op == 5 and isinstance(value, list) and value:
        return _set(obj, path, value + value)  # duplicates (lane ids, agents, times)
    if op == 6 and isinstance(value, str):
        return _set(obj, path, str(rng.choice(["../../x", "a/b", ".hidden", "ok_token", "\u00e9", "x" * 300])))
    return _set(obj, path, WEIRD[int(rng.integers(len(WEIRD)))])


def deep_text(text: str, rng: np.random.Generator) -> str:
    """10^5 nested lists (deeper than Python's recursion limit) put after a comma of ``text``."""
    commas = [i for i, ch in enumerate(text) if ch == ","] or [len(text) - 1]
    at = commas[int(rng.integers(len(commas)))] + 1
    return text[:at] + "[" * 100_000 + "]" * 100_000 + "," + text[at:]


def mutate_bytes(data: bytes, rng: np.random.Generator) -> bytes:
    if rng.random() < 0.1:
        return deep_text(data.decode("utf-8", "replace"), rng).encode()
    if rng.random() < 0.5:
        return data[: int(rng.integers(len(data)))]
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 8))):
        b[int(rng.integers(len(b)))] = int(rng.integers(256))
    return bytes(b)


def _run(argv, capsys) -> tuple[int, str, str]:
    rc = main(argv)  # an exception escaping here fails the test: that is a traceback
    out, err = capsys.readouterr()
    assert "internal error" not in err and "Traceback" not in err, f"{argv}: {err}"
    assert rc in (0, 2), f"{argv}: exit {rc}: {err}"
    if rc == 2:
        assert err.startswith("r2se: error: ") and err.count("\n") == 1, f"{argv}: not one clean line: {err!r}"
    return rc, out, err


def _check_scores(out: str) -> int:
    rows = json.loads(out)
    for r in rows:
        for k in ("NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS"):
            assert 0.0 <= r[k] <= 1.0, r
    return len(rows)


@pytest.fixture(scope="module")
def base():
    d = json.loads(Path(PARITY_FILES[0]).read_text())
    return d["scene"], [c["poses"] for c in d["cases"][:4]]


def test_fuzz_scene_files(base, tmp_path, capsys):
    rng = np.random.default_rng([SEED, 1])
    scene, poses = base
    pf = tmp_path / "poses.json"
    pf.write_text(json.dumps(poses))
    text = json.dumps(scene)
    accepted = 0
    for i in range(N_SCENES):
        f = tmp_path / f"scene_{i}.json"
        if rng.random() < 0.8:
            f.write_text(json.dumps(mutate_json(scene, rng)))
        else:
            f.write_bytes(mutate_bytes(text.encode(), rng))
        rc, out, _ = _run(["score", str(f), str(pf), "--json"], capsys)
        if rc == 0:
            accepted += _check_scores(out) > 0
    assert 0 < accepted < N_SCENES  # both paths were exercised


def test_fuzz_candidate_arrays(base, tmp_path, capsys):
    rng = np.random.default_rng([SEED, 2])
    scene, poses = base
    sf = tmp_path / "scene.json"
    sf.write_text(json.dumps(scene))
    accepted = 0
    for i in range(N_CANDIDATES):
        kind = int(rng.integers(4))
        if kind == 0:  # structural JSON mutations of the [M, 8, 3] list
            f = tmp_path / f"c{i}.json"
            f.write_text(json.dumps(mutate_json(poses, rng)))
        elif kind == 1:  # numeric arrays of odd shapes and values
            shape = [(0, 8, 3), (4, 8, 3), (8, 3), (2, 8, 2), (3, 7, 3), (1, 8, 3, 1), (5,)][int(rng.integers(7))]
            a = rng.normal(0, 10, shape)
            if a.size:
                a.reshape(-1)[int(rng.integers(a.size))] = rng.choice([np.nan, np.inf, 1e30, -1e300, 0.0])
            f = tmp_path / f"c{i}.npy"
            with np.errstate(invalid="ignore", over="ignore"):
                np.save(f, a.astype(rng.choice([np.float64, np.float32, np.int64])))
        elif kind == 2:  # damaged .npy files (headers, truncation)
            buf = io.BytesIO()
            np.save(buf, np.asarray(poses))
            f = tmp_path / f"c{i}.npy"
            f.write_bytes(mutate_bytes(buf.getvalue(), rng))
        else:  # damaged JSON text, objects of the wrong form
            f = tmp_path / f"c{i}.json"
            f.write_bytes(mutate_bytes(json.dumps({"poses": poses}).encode(), rng))
        rc, out, _ = _run(["score", str(sf), str(f), "--json"], capsys)
        if rc == 0:
            accepted += _check_scores(out) > 0
    assert 0 < accepted < N_CANDIDATES


def _shard_bytes() -> bytes:
    from r2se.data.io import save_bulk, scene_from_dict

    scenes = []
    for i, p in enumerate(PARITY_FILES[:2]):
        d = json.loads(Path(p).read_text())["scene"]
        d["token"] = f"scene_{i}"
        scenes.append(scene_from_dict(d))
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        save_bulk(Path(tmp) / "s.r2sb", scenes)
        return (Path(tmp) / "s.r2sb").read_bytes()


def _members(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _write_members(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, arr in arrays.items():
            m = io.BytesIO()
            np.lib.format.write_array(m, np.asarray(arr), allow_pickle=False)
            zf.writestr(f"{name}.npy", m.getvalue())
    path.write_bytes(buf.getvalue())


def test_fuzz_bulk_shards(tmp_path, capsys):
    rng = np.random.default_rng([SEED, 3])
    good = _shard_bytes()
    members = _members(good)
    header = json.loads(bytes(members["index_json"]).decode())
    accepted = 0
    for i in range(N_SHARDS):
        f = tmp_path / f"s{i}.r2sb"
        kind = int(rng.integers(3))
        if kind == 0:  # bytes damaged
            f.write_bytes(mutate_bytes(good, rng))
        elif kind == 1:  # a member missing, retyped, reshaped or with bad offsets
            arrays = dict(members)
            name = sorted(arrays)[int(rng.integers(len(arrays)))]
            op = int(rng.integers(5))
            if op == 0:
                del arrays[name]
            elif op == 1:
                arrays[name] = arrays[name][: int(rng.integers(len(arrays[name]) + 1))]
            elif op == 2:
                arrays[name] = arrays[name].astype(np.float32) * rng.choice([1.0, 1e38, np.nan])
            elif op == 3:
                arrays[name] = arrays[name].reshape(-1)[:, None] if arrays[name].ndim == 1 else arrays[name].reshape(-1)
            else:
                arrays[name] = np.asarray(arrays[name]) + int(rng.integers(-3, 4))
            _write_members(f, arrays)
        else:  # the JSON index mutated
            arrays = dict(members)
            text = json.dumps(mutate_json(header, rng))
            arrays["index_json"] = np.frombuffer(text.encode(), dtype=np.uint8)
            _write_members(f, arrays)
        rc, _, _ = _run(["scene", "validate", str(f)], capsys)
        accepted += rc == 0
    assert accepted < N_SHARDS


def test_fuzz_configs(tmp_path):
    """Configs are read by every command before any work: ConfigError or a valid RunConfig, nothing else."""
    import yaml

    from r2se.config import ConfigError
    from r2se.run import load_run_config

    rng = np.random.default_rng([SEED, 4])
    base = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "default.yaml").read_text())
    fields = ["seed", "workers", "data_seed", "sigma_sweep", "ablations", "pretrain", "pretrain.epochs",
              "pretrain.lr", "pretrain.model.d_model", "refine.epochs", "refine.adapters.k", "gate.sigma",
              "gate.sigma_grid", "mine.eps_percent", "refine.objective", "nonsense", "pretrain.w_subscores"]
    values = ["abc", "2.5", ".inf", "-1", "3", "[2.0]", "true", "1", "null", "{}", "[1, 2]", "'x'", "0", "1e400",
              "{a: 1}", ": :", "[[[[1]]]]"]
    accepted = 0
    for i in range(N_CONFIGS):
        f = tmp_path / f"c{i}.yaml"
        overrides = []
        if rng.random() < 0.5:
            f.write_text(json.dumps(mutate_json(base, rng)) if rng.random() < 0.8  # JSON is YAML
                         else mutate_bytes(yaml.safe_dump(base).encode(), rng).decode("utf-8", "replace"))
        else:
            f.write_text(yaml.safe_dump(base))
            overrides = [f"{rng.choice(fields)}={rng.choice(values)}"]
        try:
            cfg = load_run_config(str(f), overrides, None, None)
        except ConfigError as exc:
            assert str(exc) and "\n" not in str(exc).strip() or "YAML" in str(exc)
            continue
        accepted += 1
        assert cfg.pretrain.epochs >= 1 and 0 <= cfg.gate.sigma <= 1 and cfg.workers >= 0
        assert all(0 <= s <= 1 for s in cfg.sigma_sweep)
    assert 0 < accepted < N_CONFIGS
