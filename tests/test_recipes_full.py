"""recipes/full.yaml and its ablations against the spec (tio-prompts.md §5, §6), and
``tio-data plan`` against the build it predicts.

Tests that load full.yaml need every task of TiO's mixture: until the engineers writing
them are done they skip, naming the missing task.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tio_data.cli import app
from tio_data.config.recipe import Recipe, load_recipe
from tio_data.outputs.dry_plan_report import PlanReport
from tio_data.pipeline import EmptyTrainingSplitError, run_build
from tio_data.prompts import TASKS

REPO = Path(__file__).resolve().parents[1]
RECIPES = REPO / "recipes"
IVG = RECIPES / "ivg.yaml"
FULL = RECIPES / "full.yaml"
runner = CliRunner()

# §5, in the order of its table (the rounding takes from the last entries).
FULL_TRAIN = [
    ("invig", "invig_question", 1.0),
    ("invig", "invig_answer", 1.0),
    ("invig", "invig_grounding", 1.0),
    ("guesswhat", "guesswhat_question", 1.0),
    ("guesswhat", "guesswhat_answer", 1.0),
    ("guesswhat", "guesswhat_grounding", 1.0),
    ("visdial", "visdial_question", 1.0),
    ("visdial", "visdial_answer", 1.0),
    ("visdial", "visdial_caption", 0.2),
    ("refcoco", "refcoco_grounding", 0.3),
    ("refcocog", "refcoco_grounding", 0.3),
    ("refcocoplus", "refcoco_grounding", 0.3),
    ("cc_sbu_align", "cc_sbu_align_caption", 1.0),
    ("llava_instruct_150k", "llava_instruct_150k", 0.7),
    ("llava_conversation_58k", "llava_conversation_58k", 1.0),
    ("llava_complex_reasoning_77k", "llava_complex_reasoning_77k", 0.7),
    ("llava_detail_23k", "llava_detail_23k", 0.7),
    ("openimages", "openimages_detection", 0.5),
]
FULL_VALIDATION = [("invig", "invig_grounding", 0.1), ("guesswhat", "guesswhat_grounding", 1.0)]
FULL_TEST = [
    ("guesswhat", "guesswhat_grounding", 1.0, 0),
    ("invig", "invig_grounding", 1.0, 0),
    ("guesswhat", "guesswhat_answer", 1.0, 0),
    ("invig", "invig_answer", 1.0, 0),
]
MIXTURE_TASKS = sorted({task for _, task, _ in FULL_TRAIN})

Entry = tuple[str, str, str, float, int | None]  # (split, source, task, p, style)


def require_tasks(names: list[str]) -> None:
    for name in names:
        if name not in TASKS:
            pytest.skip(f"task {name} not registered yet")


def entries(r: Recipe) -> set[Entry]:
    return {(sp, e.source, e.task, e.p, e.style) for sp, s in r.splits.items() for e in s.tasks}


def train_entries_of(*sources: str) -> set[Entry]:
    return {("train", s, t, p, None) for s, t, p in FULL_TRAIN if s in sources}


ALL_SOURCES = tuple(dict.fromkeys(s for s, _, _ in FULL_TRAIN))
DIALOG = ("visdial", "cc_sbu_align", *(s for s in ALL_SOURCES if s.startswith("llava")))
VG = ("refcoco", "refcocog", "refcocoplus", "openimages")
IVG_SOURCES = ("invig", "guesswhat")

# TiO's ablation base (§6): VisDial 0.3/0.3/0.1, validation invig_grounding p=1 alone, and
# the configs' test sections (no invig_answer).
TIO_BASE_REMOVED = train_entries_of("visdial") | {
    ("validation", "invig", "invig_grounding", 0.1, None),
    ("validation", "guesswhat", "guesswhat_grounding", 1.0, None),
    ("test", "invig", "invig_answer", 1.0, 0),
}
TIO_BASE_ADDED = {
    ("train", "visdial", "visdial_question", 0.3, None),
    ("train", "visdial", "visdial_answer", 0.3, None),
    ("train", "visdial", "visdial_caption", 0.1, None),
    ("validation", "invig", "invig_grounding", 1.0, None),
}
_VISDIAL_ADDED = {e for e in TIO_BASE_ADDED if e[1] == "visdial"}
_OTHERS_ADDED = TIO_BASE_ADDED - _VISDIAL_ADDED


def _without(*sources: str) -> tuple[set[Entry], set[Entry]]:
    """(removed, added) of a TiO ablation config: the base's changes, then ``sources``'
    training entries removed (the base's VisDial entries with them)."""
    added = set(_OTHERS_ADDED) | (set() if "visdial" in sources else _VISDIAL_ADDED)
    return TIO_BASE_REMOVED | train_entries_of(*sources), added


ABLATIONS: dict[str, tuple[set[Entry], set[Entry]]] = {
    # the paper's reading (§5 last paragraph): training entries removed from full
    "only_guesswhat.yaml": (train_entries_of(*(set(ALL_SOURCES) - {"guesswhat"})), set()),
    "only_invig.yaml": (train_entries_of(*(set(ALL_SOURCES) - {"invig"})), set()),
    "wo_dialog.yaml": (train_entries_of(*DIALOG), set()),  # §6 removes cc_sbu_align too
    "wo_vg.yaml": (train_entries_of(*VG), set()),
    "wo_ivg.yaml": (train_entries_of(*IVG_SOURCES), set()),
    "wo_guesswhat.yaml": (train_entries_of("guesswhat"), set()),
    # TiO's exact configs (§6)
    "ablations/tio/base.yaml": (TIO_BASE_REMOVED, TIO_BASE_ADDED),
    "ablations/tio/wo_dialog.yaml": _without(*DIALOG),
    "ablations/tio/wo_vg.yaml": _without(*VG),
    "ablations/tio/wo_ivg.yaml": _without(*IVG_SOURCES),
    "ablations/tio/wo_guesswhat.yaml": _without("guesswhat"),
    "ablations/tio/only_invig.yaml": _without(*(set(ALL_SOURCES) - {"invig"})),
    "ablations/tio/only_guesswhat.yaml": _without(*(set(ALL_SOURCES) - {"guesswhat"})),
}


def test_full_is_tios_mixture() -> None:
    require_tasks(MIXTURE_TASKS)
    r = load_recipe(FULL)
    train = r.splits["train"]
    assert [(e.source, e.task, e.p) for e in train.tasks] == FULL_TRAIN
    assert all(e.style is None for e in train.tasks)
    assert (train.round_total_to, train.draw) == (512, "random")
    assert [(e.source, e.task, e.p) for e in r.splits["validation"].tasks] == FULL_VALIDATION
    assert [(e.source, e.task, e.p, e.style) for e in r.splits["test"].tasks] == FULL_TEST
    assert r.evaluation_splits is None  # RefCOCO's testA/testB etc. are evaluation splits
    assert r.train_split == "train"
    sources = {name: (s.adapter, s.path, s.options) for name, s in r.sources.items()}
    assert sources == {
        "invig": ("invig", "invig", {}),
        "guesswhat": ("guesswhat", "guesswhat", {"status": ["success"]}),
        "visdial": ("visdial", "visdial", {}),
        "refcoco": ("refcoco", "refcoco/refcoco", {}),
        "refcocog": ("refcoco", "refcoco/refcocog", {}),
        "refcocoplus": ("refcoco", "refcoco/refcoco+", {}),
        "cc_sbu_align": ("cc_sbu_align", "cc_sbu_align", {}),
        "llava_instruct_150k": ("llava", "llava", {"file": "llava_instruct_150k"}),
        "llava_conversation_58k": ("llava", "llava", {"file": "conversation_58k"}),
        "llava_complex_reasoning_77k": ("llava", "llava", {"file": "complex_reasoning_77k"}),
        "llava_detail_23k": ("llava", "llava", {"file": "detail_23k"}),
        "openimages": ("openimages", "openimages", {}),
    }
    # full's InViG/GuessWhat?! part is recipes/ivg.yaml
    ivg = load_recipe(IVG)
    assert {e for e in entries(r) if e[1] in IVG_SOURCES} == entries(ivg)
    assert {k: r.sources[k] for k in ivg.sources} == ivg.sources


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_ablation_differs_from_full_by_exactly_the_spec_entries(name: str) -> None:
    require_tasks(MIXTURE_TASKS)
    full, ablation = load_recipe(FULL), load_recipe(RECIPES / name)
    removed, added = ABLATIONS[name]
    assert entries(full) - entries(ablation) == removed
    assert entries(ablation) - entries(full) == added
    # sources stay (their evaluation images stay out of training); everything else is full's
    assert ablation.sources == full.sources
    same = {"version", "sources", "splits", "name", "description"}
    assert ablation.model_dump(exclude=same) == full.model_dump(exclude=same)
    assert ablation.name != full.name and ablation.sha256() != full.sha256()
    # order is kept: the rounding takes from the last entries
    kept = [(e.source, e.task) for e in ablation.splits["train"].tasks]
    assert kept == [(s, t) for s, t, _ in FULL_TRAIN if (s, t) in set(kept)]


def test_every_recipe_file_loads() -> None:
    require_tasks(MIXTURE_TASKS)
    paths = sorted(RECIPES.rglob("*.yaml"))
    assert {p.relative_to(RECIPES).as_posix() for p in paths} >= {"ivg.yaml", "full.yaml"} | set(
        ABLATIONS
    )
    names = [load_recipe(p).name for p in paths]
    assert len(set(names)) == len(names)  # every recipe has a name of its own


# ---------------------------------------------------------------- tio-data plan


def plan_json(*args: str) -> PlanReport:
    result = runner.invoke(app, ["plan", *args, "--json", "--no-progress"])
    assert result.exit_code == 0, result.output
    return PlanReport.model_validate_json(result.stdout)


def expected_samples(recipe: Recipe, report: PlanReport) -> dict[tuple[str, str, str], int]:
    """TiO's mixing rule (§5) computed here from the plan's record counts: n = int(p *
    count) per entry, the split total rounded down by taking from the last entries."""
    out = {}
    for split, spec in recipe.splits.items():
        assert spec.draw == "random" and spec.epochs == 1  # one sample per draw
        ns = [int(e.p * report.sources[e.source].splits[split].available) for e in spec.tasks]
        excess = sum(ns) % spec.round_total_to
        for i in reversed(range(len(ns))):
            take = min(ns[i], excess)
            ns[i] -= take
            excess -= take
        for e, n in zip(spec.tasks, ns, strict=True):
            out[(split, e.source, e.task)] = n
    return out


def assert_plan_is_the_build(recipe_path: Path, sources: Path, tmp_path: Path) -> PlanReport:
    recipe = load_recipe(recipe_path)
    # the bad demo tree has a cut gzip member in an evaluation file: its rest is unknown
    flag = "--allow-unknown-evaluation-images"
    report = plan_json("--recipe", str(recipe_path), "--sources", str(sources), flag)
    for info in report.sources.values():
        for n in info.splits.values():
            assert n.read == n.rejected + n.excluded + n.available
    expected = expected_samples(recipe, report)
    planned = {(c.split, c.source, c.task): c.samples for c in report.samples}
    assert {k: v for k, v in planned.items() if v} == {k: v for k, v in expected.items() if v}

    built = run_build(
        recipe_path, sources, tmp_path / "built", progress=False, unknown_evaluation_images="warn"
    )
    m = built.manifest
    built: dict[tuple[str, str, str], int] = {}
    for c in m["counts"]:  # per style; the plan counts per task
        key = (c["split"], c["source"], c["task"])
        built[key] = built.get(key, 0) + c["samples"]
    assert built == {k: v for k, v in expected.items() if v}
    assert m["samples"] == report.samples_total
    for split, info in report.splits.items():
        got = m["splits"][split]
        assert (got["planned"], got["shards"], got["images"]) == (
            info.samples,
            info.shards,
            info.images,
        )
    for source, info in report.sources.items():
        rec = m["sources"][source]
        assert rec["read"] == info.read and rec["rejected"] == info.rejected
        assert rec["used"] == info.used and rec["not_drawn"] == info.not_drawn
        assert rec["excluded"] == info.excluded_by_id + info.excluded_by_content
        assert rec["rejected_by_reason"] == info.rejected_by_reason
        read_in_files = sum(i["read"] for i in m["inputs"] if i["source"] == source)
        assert read_in_files == info.read
    assert [e.model_dump() for e in report.mixing] == m["mixing"]
    exclusion = {k: v for k, v in m["exclusion"].items() if k not in ("file", "file_sha256")}
    # the header-only plan decodes no image, so it cannot look for near-copies: its counts
    # are the build's when the build found none, as on the demo trees
    near = exclusion.pop("near_duplicates")
    assert near is None or near["pairs"] == 0
    planned_exclusion = report.exclusion.model_dump()
    assert planned_exclusion.pop("near_duplicates") is None
    assert planned_exclusion == exclusion
    return report


@pytest.mark.slow
@pytest.mark.parametrize("tree", ["demo_sources", "bad_demo_sources"])
def test_plan_counts_are_the_builds(
    tree: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    """On the good demo tree, and on the one with a planted bad record of every kind
    (rejects of every stage: unreadable lines, cut gzip members, duplicates, images)."""
    report = assert_plan_is_the_build(IVG, request.getfixturevalue(tree), tmp_path)
    assert report.work is None and report.image_check == "header"
    assert report.recipe.sha256 == load_recipe(IVG, unknown_evaluation_images="warn").sha256()
    assert report.samples_total > 0 and report.splits["train"].samples % 512 == 0


@pytest.mark.slow
def test_plan_counts_are_the_builds_for_full(demo_sources: Path, tmp_path: Path) -> None:
    require_tasks(MIXTURE_TASKS)
    for name, spec in load_recipe(FULL).sources.items():
        if not (demo_sources / spec.path).is_dir():  # its demo generator is not wired in yet
            pytest.skip(f"the demo sources have no {spec.path} (source {name} of full.yaml)")
    assert_plan_is_the_build(FULL, demo_sources, tmp_path)


@pytest.mark.slow
def test_plan_with_out_is_resumed_by_the_build(demo_sources: Path, tmp_path: Path) -> None:
    """plan --out leaves the scan and plan in OUT/.work; the build then only writes, and
    gives the same output as a build from scratch."""
    out = tmp_path / "out"
    report = plan_json("--recipe", str(IVG), "--sources", str(demo_sources), "--out", str(out))
    assert report.work == str(out)
    scans = sorted((out / ".work" / "scan").rglob("*.arrow"))
    assert scans
    before = {p: p.stat().st_mtime_ns for p in scans}
    plan_file = out / ".work" / "plan" / "plan.json"
    plan_mtime = plan_file.stat().st_mtime_ns
    resumed = run_build(IVG, demo_sources, out, progress=False, keep_work=True).manifest
    assert {p: p.stat().st_mtime_ns for p in scans} == before
    assert plan_file.stat().st_mtime_ns == plan_mtime
    fresh = run_build(IVG, demo_sources, tmp_path / "fresh", progress=False).manifest
    assert json.dumps(resumed, sort_keys=True) == json.dumps(fresh, sort_keys=True)
    # a plan of the finished build (work kept) reports the same again
    again = plan_json("--recipe", str(IVG), "--sources", str(demo_sources), "--out", str(out))
    assert again == report
    # without the kept work there is nothing to report from: one clear line
    plain = runner.invoke(
        app,
        [
            "plan",
            "--recipe",
            str(IVG),
            "--sources",
            str(demo_sources),
            "--out",
            str(tmp_path / "fresh"),
            "--no-progress",
        ],
    )
    assert plain.exit_code == 2
    assert "holds this build, finished" in plain.output and "tio-data summary" in plain.output


def test_plan_text_output(demo_sources: Path) -> None:
    result = runner.invoke(
        app, ["plan", "--recipe", str(IVG), "--sources", str(demo_sources), "--no-progress"]
    )
    assert result.exit_code == 0, result.output
    for title in ("records per source and split", "mixing", "output splits", "leakage control"):
        assert title in result.output
    assert "samples planned in" in result.output and "image headers only" in result.output


def test_plan_help_has_an_example() -> None:
    result = runner.invoke(app, ["plan", "--help"])
    assert result.exit_code == 0
    assert "Example: tio-data plan --recipe" in result.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--recipe", str(IVG), "--sources", "/nonexistent/sources"], "sources folder not found"),
        (["--recipe", "/nonexistent/r.yaml", "--sources", "."], "recipe not found"),
    ],
)
def test_plan_errors_are_one_line(args: list[str], message: str) -> None:
    result = runner.invoke(app, ["plan", *args, "--no-progress"])
    assert result.exit_code == 2
    assert message in result.output
    assert "Traceback" not in result.output


def test_plan_refuses_an_out_that_is_not_a_build(demo_sources: Path, tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    result = runner.invoke(
        app,
        [
            "plan",
            "--recipe",
            str(IVG),
            "--sources",
            str(demo_sources),
            "--out",
            str(out),
            "--no-progress",
        ],
    )
    assert result.exit_code == 2
    assert "not a tio-data output" in result.output
    assert (out / "notes.txt").read_text() == "mine" and not (out / ".work").exists()


# ---------------------------------------------------------------- every recipe, built

PAPER_RECIPES = [
    "full",
    "only_guesswhat",
    "only_invig",
    "wo_dialog",
    "wo_vg",
    "wo_ivg",
    "wo_guesswhat",
]
TIO_RECIPES = sorted(p.stem for p in (RECIPES / "ablations" / "tio").glob("*.yaml"))


@pytest.fixture(scope="module")
def demo_scale_3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tio_data.demo import write_demo_sources

    return write_demo_sources(tmp_path_factory.mktemp("demo3") / "tree", scale=3).root


def _build_and_check(recipe_path: Path, sources: Path, tmp_path: Path) -> dict:
    """The build equals the mixing rule computed from plan --json, validates, and
    webdataset and `datasets` read every sample."""
    import webdataset as wds

    from tio_data.tools.validate import validate_build

    assert_plan_is_the_build(recipe_path, sources, tmp_path)
    out = tmp_path / "built"
    report = validate_build(out)
    assert report.ok, report.problems[:5]
    m = json.loads((out / "manifest.json").read_text())
    urls = [str(out / e["name"]) for e in m["shards"]]
    assert sum(1 for _ in wds.WebDataset(urls, shardshuffle=False)) == m["samples"]
    # `datasets` with the features declared from the Sample model (no inference from a
    # shard's first samples, which fails when a field is null there and set later)
    datasets = pytest.importorskip("datasets")
    from tio_data.outputs.hf_features import sample_features

    files = {
        split: [str(out / e["name"]) for e in m["shards"] if e["split"] == split]
        for split in m["splits"]
        if m["splits"][split]["samples"]
    }
    ds = datasets.load_dataset(
        "webdataset", data_files=files, features=sample_features(), cache_dir=str(tmp_path / "hf")
    )
    for split in files:
        assert ds[split].num_rows == m["splits"][split]["samples"]
    row = ds[next(iter(files))][0]
    assert row["jpg"].size == (row["json"]["image"]["width"], row["json"]["image"]["height"])
    return m


def _enough_to_train(recipe_path: Path, sources: Path, tmp_path: Path) -> Path:
    """``recipe_path``, or, when its training split draws fewer samples than its
    ``round_total_to`` on these small demo sources (TiO's 512: several ablations at demo
    scale), the build's one ``error:`` checked and the recipe with ``round_total_to: 1``."""
    flag = "--allow-unknown-evaluation-images"
    report = plan_json("--recipe", str(recipe_path), "--sources", str(sources), flag)
    if report.splits["train"].samples:
        return recipe_path
    with pytest.raises(EmptyTrainingSplitError, match="round_total_to 512 > "):
        run_build(recipe_path, sources, tmp_path / "empty", progress=False)
    assert not (tmp_path / "empty" / "manifest.json").exists()
    smaller = tmp_path / f"{recipe_path.stem}_round_1.yaml"
    smaller.write_text(
        f"extends: {json.dumps(str(recipe_path))}\nname: {recipe_path.stem}_round_1\n"
        "splits: {train: {round_total_to: 1}}\n"
    )
    return smaller


@pytest.mark.slow
@pytest.mark.parametrize("name", PAPER_RECIPES + [f"tio/{n}" for n in TIO_RECIPES])
def test_every_recipe_builds_on_the_demo_sources(
    name: str, demo_sources: Path, tmp_path: Path
) -> None:
    require_tasks(MIXTURE_TASKS)
    path = RECIPES / f"{name}.yaml" if "/" not in name else RECIPES / "ablations" / f"{name}.yaml"
    m = _build_and_check(_enough_to_train(path, demo_sources, tmp_path), demo_sources, tmp_path)
    assert m["splits"]["train"]["samples"] % m["recipe"]["resolved"]["splits"]["train"][
        "round_total_to"
    ] == 0


@pytest.mark.slow
def test_full_at_scale_3_reaches_every_source_and_loads_with_datasets(
    demo_scale_3: Path, tmp_path: Path
) -> None:
    """At scale 3 most sources of full reach the training split (at scale 1 TiO's rounding
    to 512, which takes from the last entries, leaves only the first ones), and the shards
    load with `datasets`."""
    require_tasks(MIXTURE_TASKS)
    m = _build_and_check(FULL, demo_scale_3, tmp_path)
    used = {s for s, rec in m["sources"].items() if rec["used"]}
    assert used >= {
        "guesswhat",
        "invig",
        "visdial",
        "refcoco",
        "refcocog",
        "refcocoplus",
        "cc_sbu_align",
    }
    datasets = pytest.importorskip("datasets")
    out = tmp_path / "built"
    files = {split: sorted(str(p) for p in out.glob(f"{split}-*.tar")) for split in m["splits"]}
    ds = datasets.load_dataset("webdataset", data_files=files)
    for split in files:
        assert ds[split].num_rows == m["splits"][split]["samples"]


@pytest.mark.slow
def test_the_recipes_existence_wording_reaches_the_samples(
    demo_sources: Path, tmp_path: Path
) -> None:
    import webdataset as wds

    recipe = tmp_path / "exist.yaml"
    recipe.write_text(
        "version: 1\nname: exist\nsources:\n  openimages: {adapter: openimages, path: openimages}\n"
        "evaluation_splits: null\n"
        'existence: {question: "do you see a {category}?", answer_yes: "i do.",\n'
        '            answer_no: "i do not."}\n'
        "splits:\n  train:\n    tasks:\n"
        "      - {source: openimages, task: openimages_existence, p: 1}\n"
    )
    out = tmp_path / "out"
    m = run_build(recipe, demo_sources, out, progress=False).manifest
    urls = [str(out / e["name"]) for e in m["shards"]]
    samples = [json.loads(s["json"]) for s in wds.WebDataset(urls, shardshuffle=False)]
    assert samples and all(
        s["src_text"].startswith(" \n#instruction: do you see a ") for s in samples
    )
    assert {s["tgt_text"] for s in samples} <= {" i do.", " i do not."}


@pytest.mark.slow
@pytest.mark.parametrize(
    "name", [n for n in PAPER_RECIPES if n != "full"] + [f"tio/{n}" for n in TIO_RECIPES]
)
def test_the_ablations_build_at_scale_3(name: str, demo_scale_3: Path, tmp_path: Path) -> None:
    """The second scale of the acceptance: each ablation's (the paper's and TiO's exact
    configs) counts equal the mixing rule from plan --json, it validates and webdataset
    reads every sample."""
    require_tasks(MIXTURE_TASKS)
    path = RECIPES / f"{name}.yaml" if "/" not in name else RECIPES / "ablations" / f"{name}.yaml"
    m = _build_and_check(_enough_to_train(path, demo_scale_3, tmp_path), demo_scale_3, tmp_path)
    assert m["splits"]["train"]["samples"] % m["recipe"]["resolved"]["splits"]["train"][
        "round_total_to"
    ] == 0


@pytest.mark.slow
def test_plan_reads_headers_unless_told_to_decode(demo_sources: Path, tmp_path: Path) -> None:
    """Without --out the plan reads image headers only (fast; a truncated image is counted
    as available); --decode counts it as the build does, rejected."""
    import gzip
    import shutil

    src = tmp_path / "src"
    shutil.copytree(demo_sources, src)
    with gzip.open(src / "guesswhat" / "guesswhat.train.jsonl.gz") as fh:
        game = json.loads(fh.readline())
    name = game["image"]["file_name"]
    image = src / "coco" / name.split("_")[1] / name
    data = image.read_bytes()
    assert data[:3] == b"\xff\xd8\xff"
    image.write_bytes(data[: len(data) * 2 // 3])
    header = plan_json("--recipe", str(IVG), "--sources", str(src))
    decoded = plan_json("--recipe", str(IVG), "--sources", str(src), "--decode")
    assert (header.image_check, decoded.image_check) == ("header", "decode")
    gw_header, gw_decoded = header.sources["guesswhat"], decoded.sources["guesswhat"]
    assert "image_corrupt" not in gw_header.rejected_by_reason
    assert gw_decoded.rejected_by_reason["image_corrupt"] >= 1
    assert gw_decoded.rejected > gw_header.rejected
    result = runner.invoke(
        app,
        [
            "plan",
            "--recipe",
            str(IVG),
            "--sources",
            str(src),
            "--out",
            str(tmp_path / "o"),
            "--no-decode",
        ],
    )
    assert result.exit_code == 2 and "needs --decode" in result.output
