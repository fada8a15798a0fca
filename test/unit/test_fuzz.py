"""A fuzzer in the suite: hypothesis over scenario documents, bag bytes and CLI arguments.

The property is the contract of ``contract.check_contract``: exit 0, 1 or 2, one stderr line
for 1 and 2, no traceback, no output file after exit 2, bounded time and memory. For bags it
is stronger: a mutated bag that ``inspect`` accepts (exit 0) without a warning must give the
intact bag's summary, never a silently different answer.

Profiles: ``fuzz-ci`` (the default, about a minute for the whole module) and ``fuzz-long``
(``scripts/fuzz``, ``DELTASYNC_FUZZ_PROFILE=fuzz-long``); ``DELTASYNC_FUZZ_EXAMPLES=K`` sets the
number of examples per property.
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil

import pytest
import yaml
from contract import (
    EXAMPLE1_MODEL,
    EXAMPLE2_MODEL,
    check_contract,
    forge_metadata,
    metadata_entries,
    records,
    run_cli,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

_COMMON = dict(deadline=None, suppress_health_check=list(HealthCheck), derandomize=False)
settings.register_profile("fuzz-ci", max_examples=25, database=None, **_COMMON)
settings.register_profile("fuzz-long", max_examples=2000, **_COMMON)
PROFILE = settings.get_profile(os.environ.get("DELTASYNC_FUZZ_PROFILE", "fuzz-ci"))
if os.environ.get("DELTASYNC_FUZZ_EXAMPLES"):  # e.g. scripts/fuzz with a budget of its own
    PROFILE = settings(PROFILE, max_examples=int(os.environ["DELTASYNC_FUZZ_EXAMPLES"]))


def fuzz_settings(share: float = 1.0):
    """The profile, with ``share`` of its examples (the slow properties get fewer)."""
    return settings(PROFILE, max_examples=max(1, int(PROFILE.max_examples * share)))


NONCOLLAB = {
    "model": copy.deepcopy(EXAMPLE1_MODEL),
    "protocol": {"kind": "noncollaborative", "d": 0.5},
    "graph": {"kind": "vicsek", "n": 5, "directed": True},
    "disturbance": {"kind": "chirp"},
    "simulation": {"t_final": 1.0, "dt": 0.01, "seed": 1},
}
COLLAB = {
    "model": copy.deepcopy(EXAMPLE2_MODEL),
    "protocol": {"kind": "collaborative", "d": 0.5},
    "graph": {"kind": "circulant", "n": 5, "offsets": [1, 2]},
    "disturbance": {"kind": "sinusoid", "amplitude": 1.0, "frequency": 2.0},
    "simulation": {"t_final": 1.0, "dt": 0.01, "seed": 1},
}

# -- values at the extremes -------------------------------------------------------------------
EXTREME_FLOATS = st.sampled_from([
    0.0, -0.0, 1.0, -1.0, 0.5, 1e-320, 5e-324, 1e-300, 1e-12, 1e12, 1e200, 1e300, 1e308,
    -1e308, math.inf, -math.inf, math.nan, 2.0**53, 0.1,
])
EXTREME_INTS = st.sampled_from([0, 1, -1, 2, 5, 25, 121, 125, 1953125, 10**5, 10**9, 2**63,
                                10**30, -(10**30)])
TEXT = st.text(alphabet=st.characters(codec="utf-8"), max_size=20) | st.sampled_from(
    ["", "a\nb", "\x00", "é" * 5, "x" * 300, "noncollaborative", "collaborative", "vicsek",
     "edges", "table", "chirp"])
SCALARS = EXTREME_FLOATS | EXTREME_INTS | TEXT | st.booleans() | st.none() | st.floats()
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(TEXT, inner, max_size=3), max_leaves=12)


def _paths(doc, prefix=()):
    """Every key path of a document, into mappings and lists."""
    yield prefix
    if isinstance(doc, dict):
        for key, value in doc.items():
            yield from _paths(value, prefix + (key,))
    elif isinstance(doc, list):
        for index, value in enumerate(doc):
            yield from _paths(value, prefix + (index,))


def _set(doc, path, value):
    if not path:
        return value
    target = doc
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return doc


def _delete(doc, path):
    if not path:
        return doc
    target = doc
    for key in path[:-1]:
        target = target[key]
    del target[path[-1]]
    return doc


def _copy(doc):
    """A deep copy (strategies may hand out shared objects; mutations must not leak)."""
    return copy.deepcopy(doc)


GRAPHS = st.one_of(
    st.builds(lambda n, d: {"kind": "vicsek", "n": n, "directed": d},
              st.sampled_from([5, 21, 25, 121, 125, 4, 0, 1953125]), st.booleans()),
    st.builds(lambda n, o: {"kind": "circulant", "n": n, "offsets": o},
              EXTREME_INTS | st.integers(1, 30), st.lists(st.integers(-2, 40), max_size=4)),
    st.builds(lambda n, e: {"kind": "edges", "n": n, "edges": e},
              st.integers(1, 8) | EXTREME_INTS,
              st.lists(st.lists(st.integers(0, 9) | EXTREME_FLOATS, min_size=0, max_size=4),
                       max_size=12)),
    st.just({"kind": "disconnected", "n": 24}),
)
DISTURBANCES = st.one_of(
    st.sampled_from([{"kind": "chirp"}, {"kind": "sawtooth"}, {"kind": "zero"}]),
    st.builds(lambda v: {"kind": "constant", "value": v}, EXTREME_FLOATS | VALUES),
    st.builds(lambda a, f: {"kind": "sinusoid", "amplitude": a, "frequency": f},
              EXTREME_FLOATS, EXTREME_FLOATS),
    st.builds(lambda a, b, s: {"kind": "random", "amplitude": a, "bandwidth": b, "seed": s},
              EXTREME_FLOATS, EXTREME_FLOATS, EXTREME_INTS),
)
SIMULATIONS = st.fixed_dictionaries({}, optional={
    "t_final": EXTREME_FLOATS | st.sampled_from([0.05, 0.1, 2.0]),
    "dt": EXTREME_FLOATS | st.sampled_from([0.01, 0.025, 0.03]),
    "substeps": EXTREME_INTS | st.integers(1, 4),
    "seed": EXTREME_INTS,
    "divergence_bound": EXTREME_FLOATS,
    "x0": VALUES,
})


@st.composite
def scenario_documents(draw):
    """A valid document, then structure-aware mutations: values, keys, shapes, sections."""
    doc = _copy(draw(st.sampled_from([NONCOLLAB, COLLAB])))
    for _ in range(draw(st.integers(1, 3))):
        action = draw(st.sampled_from(["value", "value", "delete", "add", "shape", "graph",
                                       "disturbance", "simulation", "protocol"]))
        paths = [p for p in _paths(doc) if p]
        if action == "value":
            doc = _set(doc, draw(st.sampled_from(paths)), draw(VALUES))
        elif action == "delete":
            doc = _delete(doc, draw(st.sampled_from(paths)))
        elif action == "add":
            container = [p for p in _paths(doc) if isinstance(_get(doc, p), dict)]
            where = draw(st.sampled_from(container))
            _get(doc, where)[draw(TEXT)] = draw(VALUES)
        elif action == "shape":
            matrices = [p for p in paths if isinstance(_get(doc, p), list)
                        and _get(doc, p) and isinstance(_get(doc, p)[0], list)]
            if matrices:
                path = draw(st.sampled_from(matrices))
                rows = _get(doc, path)
                if draw(st.booleans()):
                    rows.append(list(rows[0]))
                else:
                    for row in rows:
                        row.append(draw(EXTREME_FLOATS))
        elif action == "graph":
            doc["graph"] = _copy(draw(GRAPHS))
        elif action == "disturbance":
            doc["disturbance"] = _copy(draw(DISTURBANCES))
        elif action == "simulation":
            doc["simulation"] = _copy(draw(SIMULATIONS))
        elif action == "protocol" and isinstance(doc.get("protocol"), dict):
            key = draw(st.sampled_from(["d", "delta", "rho0", "alpha0", "eta", "epsilon", "Q",
                                        "S", "T", "H1"]))
            doc["protocol"][key] = draw(EXTREME_FLOATS | VALUES)
    return doc


def _get(doc, path):
    for key in path:
        doc = doc[key]
    return doc


TEXT_MUTATIONS = st.sampled_from(["none", "none", "duplicate", "nest", "alias", "truncate",
                                  "bytes"])


def _render(doc, mutation: str, draw_int) -> bytes:
    text = yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)
    lines = text.splitlines(keepends=True)
    if mutation == "duplicate" and lines:
        at = draw_int(len(lines))
        lines.insert(at, lines[at])
    elif mutation == "nest":
        depth = [40, 1000, 30000][draw_int(3)]
        lines.append("name: " + "[" * depth + "]" * depth + "\n")
    elif mutation == "alias":
        laugh = "&a0 [1, 2]"
        for level in range(1, 3 + draw_int(7)):
            laugh = f"&a{level} [{laugh}, " + ", ".join([f"*a{level - 1}"] * 9) + "]"
        lines = [line.replace("  kind: vicsek\n", f"  kind: edges\n  edges: [{laugh}]\n")
                 for line in lines]
    elif mutation == "truncate" and text:
        return text.encode()[: draw_int(len(text.encode()))]
    elif mutation == "bytes":
        data = bytearray("".join(lines).encode())
        if data:
            data[draw_int(len(data))] = 0x80 | draw_int(128)
        return bytes(data)
    return "".join(lines).encode()


def _t_final_for(doc) -> str:
    """A short horizon for simulate: a few steps of the document's dt when it has one."""
    sim = doc.get("simulation") if isinstance(doc, dict) else None
    dt = sim.get("dt") if isinstance(sim, dict) else 0.01
    if isinstance(dt, (int, float)) and not isinstance(dt, bool) and 1e-6 < dt < 1e6:
        return repr(3 * float(dt))
    return "0.03"


@fuzz_settings(2.0)
@given(doc=scenario_documents(), mutation=TEXT_MUTATIONS, data=st.data(),
       verb=st.sampled_from(["design", "simulate", "simulate-out"]))
def test_scenario_documents_keep_the_contract(tmp_path_factory, doc, mutation, data, verb):
    folder = tmp_path_factory.mktemp("doc")
    path = folder / "fuzzed.yaml"
    path.write_bytes(_render(doc, mutation,
                             lambda n: data.draw(st.integers(0, max(n - 1, 0)))))
    out, png = folder / "run.mcap", folder / "run.png"
    if verb == "design":
        argv, outputs = ["design", path], ()
    elif verb == "simulate":
        argv, outputs = ["simulate", path, "--t-final", _t_final_for(doc), "--json"], ()
    else:
        argv = ["simulate", path, "--t-final", _t_final_for(doc), "--out", out, "--plot", png]
        outputs = (out, png)
    outcome = run_cli(argv)
    check_contract(outcome, outputs=outputs)
    if outcome.code != 0:  # refused or failed: no temporary file is left behind either
        leftovers = [p.name for p in folder.iterdir() if p.name.startswith(".deltasync")]
        assert not leftovers, leftovers


# -- CLI arguments -------------------------------------------------------------------------------
SCENARIO = "SCENARIO"  # replaced by a short valid scenario (1 s, 100 steps)


@st.composite
def argument_lists(draw, folder):
    verb = draw(st.sampled_from(["design", "simulate", "inspect", "launch", "bogus", ""]))
    argv = [verb] if verb else []
    first = draw(st.sampled_from([SCENARIO, "BAG", "/dev/zero", "/dev/null", str(folder),
                                  "missing.yaml", "x" * 300 + ".yaml", SCENARIO + "/x",
                                  "a\nb.yaml", ""]))
    argv.append(first)
    paths = st.sampled_from([
        str(folder / "out.mcap"), str(folder / "out.png"), str(folder / "csv"), str(folder),
        "/dev/full", "/proc/x.mcap", "/sys/x.png", str(folder / "missing" / "x.mcap"),
        str(folder / ("y" * 300 + ".mcap")), str(folder / "n\nl.png"), "", "-",
    ])
    for _ in range(draw(st.integers(0, 4))):
        option = draw(st.sampled_from(["--t-final", "--out", "--plot", "--csv", "--json",
                                       "--engine", "--help", "--unknown", "--t-final="]))
        if option == "--t-final":
            argv += [option, draw(st.sampled_from(["0.05", "0.001", "0.015", "1e308", "nan",
                                                   "inf", "-1", "0", "abc", "1e-320",
                                                   "0.0300000001"]))]
        elif option in ("--out", "--plot", "--csv"):
            argv += [option, draw(paths)]
        elif option == "--engine":
            argv += [option, draw(st.sampled_from(["lockstep", "continuous", "x"]))]
        else:
            argv.append(option)
    return argv


@pytest.fixture(scope="module")
def intact_bag(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bag")
    scenario = folder / "bag.yaml"
    scenario.write_text(yaml.safe_dump(NONCOLLAB))
    bag = folder / "intact.mcap"
    outcome = run_cli(["simulate", scenario, "--out", bag, "--json"])
    assert outcome.code == 0, outcome.stderr
    return bag, json.loads(outcome.stdout)


@fuzz_settings(1.5)
@given(data=st.data())
def test_cli_arguments_keep_the_contract(tmp_path_factory, intact_bag, data):
    folder = tmp_path_factory.mktemp("args")
    argv = data.draw(argument_lists(folder))
    if argv[:1] == ["launch"]:  # a real ROS launch is the integration tests' business
        argv = [a if a not in (SCENARIO, "BAG") else "missing.yaml" for a in argv]
    short = intact_bag[0].parent / "bag.yaml"
    argv = [str(intact_bag[0]) if a == "BAG" else str(short) if a == SCENARIO else a
            for a in argv]
    before = {str(p) for p in folder.rglob("*")} | {str(folder)}
    outcome = run_cli(argv)
    if "--help" in argv and outcome.code == 0:
        return  # argparse's help, on stdout
    outputs = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a in ("--out", "--plot", "--csv")]
    check_contract(outcome, outputs=[o for o in outputs if o.startswith(str(folder))],
                   existed=before)


# -- bag bytes ---------------------------------------------------------------------------------
SUMMARY_KEYS = ("N", "protocol", "t_final", "dt", "steps", "d", "delta", "max_zeta_tail",
                "coherent_after", "rho_final", "coherent")


@st.composite
def mutated_bags(draw, data: bytes):
    kind = draw(st.sampled_from(["truncate", "flip", "flip-metadata", "forge", "append",
                                 "flip-attachment"]))
    blob = bytearray(data)
    if kind == "truncate":
        return kind, bytes(blob[: draw(st.integers(0, len(blob) - 1))])
    if kind == "flip":
        for _ in range(draw(st.integers(1, 4))):
            blob[draw(st.integers(0, len(blob) - 1))] ^= 1 << draw(st.integers(0, 7))
        return kind, bytes(blob)
    if kind == "flip-metadata":
        start, end = draw(st.sampled_from(sorted(metadata_entries(data).values())))
        if end > start:
            blob[draw(st.integers(start, end - 1))] ^= 1 << draw(st.integers(0, 7))
        return kind, bytes(blob)
    if kind == "flip-attachment":
        spans = [(at, at + 9 + length) for at, op, length in records(data) if op == 0x09]
        start, end = draw(st.sampled_from(spans))
        blob[draw(st.integers(start + 9, end - 1))] ^= 1 << draw(st.integers(0, 7))
        return kind, bytes(blob)
    if kind == "append":
        return kind, bytes(blob) + draw(st.binary(min_size=1, max_size=64))
    key = draw(st.sampled_from(["N", "dt", "steps", "t_final", "d", "delta", "p", "n", "q",
                                "nodes_per_step", "protocol", "substeps", "format"]))
    value = draw(st.sampled_from(["100000000", "1e-300", "0", "-1", "nan", "1e308", "x",
                                  "collaborative", "4", "300", "3.0", ""]))
    return f"forge {key}={value}", forge_metadata(data, {key: value}, cut=draw(st.booleans()))


@fuzz_settings(2.0)
@given(data=st.data())
def test_bag_bytes_keep_the_contract_and_never_answer_silently(tmp_path_factory, intact_bag,
                                                              data):
    source, intact = intact_bag
    kind, blob = data.draw(mutated_bags(source.read_bytes()))
    folder = tmp_path_factory.mktemp("mutant")
    path = folder / "mutant.mcap"
    path.write_bytes(blob)
    csv_dir = folder / "csv"
    outcome = run_cli(["inspect", path, "--json", "--csv", csv_dir])
    check_contract(outcome, outputs=(csv_dir,))
    warned = any(": warning: " in line for line in outcome.lines)
    if outcome.code == 0 and not warned:
        summary = json.loads(outcome.stdout)
        for key in SUMMARY_KEYS:
            assert summary[key] == intact[key], f"{kind}: {key} {summary[key]!r} != " \
                                                f"{intact[key]!r}, without a warning"
    shutil.rmtree(folder, ignore_errors=True)
