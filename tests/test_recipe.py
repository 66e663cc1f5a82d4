"""The recipe model and TiO's mixing arithmetic."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import tio_data.config.recipe as recipe_module
from tio_data.adapters import load_checked_recipe
from tio_data.config.recipe import P_MAX, RecipeError, load_exclude_list, load_recipe

REPO = Path(__file__).resolve().parents[1]
IVG = REPO / "recipes" / "ivg.yaml"


def _edited(tmp_path: Path, old: str, new: str) -> Path:
    """ivg.yaml with one edit, written to tmp_path (the edit must apply)."""
    text = IVG.read_text()
    assert old in text, old
    path = tmp_path / "r.yaml"
    path.write_text(text.replace(old, new, 1))
    return path


def _one_line(exc: pytest.ExceptionInfo[RecipeError]) -> str:
    msg = str(exc.value)
    assert "\n" not in msg, msg
    return msg


def test_ivg_recipe_has_tio_probabilities() -> None:
    r = load_recipe(IVG)
    train = {(e.source, e.task): e.p for e in r.splits["train"].tasks}
    assert train == {
        ("invig", "invig_question"): 1.0,
        ("invig", "invig_answer"): 1.0,
        ("invig", "invig_grounding"): 1.0,
        ("guesswhat", "guesswhat_question"): 1.0,
        ("guesswhat", "guesswhat_answer"): 1.0,
        ("guesswhat", "guesswhat_grounding"): 1.0,
    }
    assert r.splits["train"].round_total_to == 512
    val = {(e.source, e.task): e.p for e in r.splits["validation"].tasks}
    assert val == {("invig", "invig_grounding"): 0.1, ("guesswhat", "guesswhat_grounding"): 1.0}
    assert {e.style for e in r.splits["test"].tasks} == {0}


def test_evaluation_splits_default_to_none(tmp_path: Path) -> None:
    """None means: every split other than train_split that a source has (the build checks)."""
    r = load_recipe(_edited(tmp_path, "evaluation_splits: [validation, test]", ""))
    assert r.evaluation_splits is None
    r = load_recipe(_edited(tmp_path, "[validation, test]", "[validation]"))
    assert r.evaluation_splits == ["validation"]


def test_seed_override_changes_the_hash() -> None:
    assert load_recipe(IVG, seed=3).seed == 3
    assert load_recipe(IVG, seed=3).sha256() != load_recipe(IVG).sha256()
    assert load_recipe(IVG).sha256() == load_recipe(IVG).sha256()


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("version: 1", "version: 2", "version"),
        (
            "{source: invig, task: invig_answer, p: 1.0}",
            "{source: invig, task: invig_question, p: 1.0}",
            "listed twice",
        ),
        (
            "{source: guesswhat, task: guesswhat_answer, p: 1.0, style: 0}",
            "{source: guesswhat, task: guesswhat_answer, p: 1.0, style: 1}",
            "has styles 0..0",
        ),
        (
            "{source: invig, task: invig_grounding, p: 0.1}",
            "{source: openimages, task: invig_grounding, p: 0.1}",
            "is not in sources",
        ),
        ("train_split: train", "train_split: validation", "cannot be an evaluation split"),
        ("grounding_parity: reject", "grounding_parity: fix", "grounding_parity"),
        ("max_samples: 1000", "max_samples: 0", "shard.max_samples"),
        ("name: ivg", "name: 'ivg v2'", "name"),
        # p: finite, at most P_MAX, a number
        ("p: 0.1", "p: 1.0e9", "less than or equal to 100"),
        ("p: 0.1", "p: 1e9", "less than or equal to 100"),  # a number, as in YAML 1.2
        ("p: 0.1", "p: .nan", "finite number"),
        ("p: 0.1", "p: .inf", "finite number"),
        ("p: 0.1", "p: '0.1'", "valid number"),
        ("p: 0.1", "p: true", "valid number"),
        # expand emits every style and turn: no repetition, no multiple-of-512 rounding
        ("draw: random", "draw: expand", "round_total_to 512 needs draw: random"),
        # the task must render the source's records
        (
            "{source: invig, task: invig_question, p: 1.0}",
            "{source: invig, task: guesswhat_question, p: 1.0}",
            "task guesswhat_question cannot render source 'invig' (adapter 'invig'; "
            "guesswhat_question renders guesswhat); tasks for adapter 'invig': invig_answer, "
            "invig_grounding, invig_question",
        ),
        ("adapter: invig", "adapter: invg", "unknown adapter 'invg'"),
        # output split names name shard files
        ("  test:\n    tasks:", "  test-a:\n    tasks:", "split name 'test-a' cannot name"),
        ("  test:\n    tasks:", "  test.a:\n    tasks:", "split name 'test.a' cannot name"),
        ("  test:\n    tasks:", "  '':\n    tasks:", "split name '' cannot name"),
        ("  test:\n    tasks:", "  _test:\n    tasks:", "split name '_test' cannot name"),
        ("  test:\n    tasks:", "  Validation:\n    tasks:", "differ only in case"),
        # duplicate keys hide typos
        ("seed: 0", "seed: 0\nseed: 1", "duplicate key 'seed' (line 9"),
        ("  invig:\n    adapter: invig", "  guesswhat:\n    adapter: invig", "duplicate key"),
        # only JSON's types
        ("status: [success]", "status: !!binary aGVsbG8=", "tag:yaml.org,2002:binary is not"),
        ("status: [success]", "status: !!set {success: null}", "is not allowed"),
    ],
)
def test_invalid_recipes(tmp_path: Path, old: str, new: str, message: str) -> None:
    path = _edited(tmp_path, old, new)
    with pytest.raises(RecipeError) as exc:
        load_checked_recipe(path)  # the recipe, and its tasks against its adapters
    msg = _one_line(exc)
    assert message in msg
    assert str(path) in msg
    assert "Value error" not in msg


def test_p_above_one_repeats_and_zero_switches_off(tmp_path: Path) -> None:
    """TiO oversamples (p > 1); an ablation switches an entry off with p = 0."""
    path = _edited(
        tmp_path,
        "{source: invig, task: invig_question, p: 1.0}",
        f"{{source: invig, task: invig_question, p: {P_MAX}}}",
    )
    text = path.read_text().replace(
        "{source: guesswhat, task: guesswhat_answer, p: 1.0}",
        "{source: guesswhat, task: guesswhat_answer, p: 0}",
    )
    path.write_text(
        text.replace(
            "{source: invig, task: invig_answer, p: 1.0}",
            "{source: invig, task: invig_answer, p: 2.5}",
        )
    )
    ps = {e.task: e.p for e in load_recipe(path).splits["train"].tasks}
    assert ps["invig_question"] == P_MAX
    assert ps["invig_answer"] == 2.5
    assert ps["guesswhat_answer"] == 0
    path.write_text(path.read_text().replace("p: 2.5", "p: 25e-1"))
    assert load_recipe(path).splits["train"].tasks[1].p == 2.5


def test_expand_refuses_p_above_one(tmp_path: Path) -> None:
    """expand already emits every style and turn: repeating it only duplicates samples."""
    path = _edited(tmp_path, "  test:\n    tasks:", "  test:\n    draw: expand\n    tasks:")
    assert load_recipe(path).splits["test"].draw == "expand"
    path.write_text(
        path.read_text().replace(
            "{source: invig, task: invig_answer, p: 1.0, style: 0}",
            "{source: invig, task: invig_answer, p: 2, style: 0}",
        )
    )
    with pytest.raises(RecipeError) as exc:
        load_recipe(path)
    assert _one_line(exc) == (
        f"invalid recipe {path}: splits.test: draw: expand already emits every style and turn "
        "of a record, so p above 1 would only duplicate samples: invig/invig_answer p=2"
    )


def test_split_names_that_name_shards(tmp_path: Path) -> None:
    path = _edited(tmp_path, "  test:\n    tasks:", "  testA:\n    tasks:")
    path.write_text(path.read_text().replace("[validation, test]", "[validation, testA]"))
    assert set(load_recipe(path).splits) == {"train", "validation", "testA"}
    path.write_text(path.read_text().replace("testA", "test_invig_2"))
    assert "test_invig_2" in load_recipe(path).splits


def test_validation_errors_are_one_line_and_bounded(tmp_path: Path) -> None:
    path = _edited(tmp_path, "p: 0.1", "p: -1")
    text = path.read_text().replace("p: 1.0", "p: x")  # 10 more errors
    path.write_text(text)
    with pytest.raises(RecipeError) as exc:
        load_recipe(path)
    msg = _one_line(exc)
    assert msg.startswith(f"invalid recipe {path}: splits.train.tasks.0.p: ")
    assert msg.count("Input should be") == 5
    assert msg.endswith("more")


def test_recipe_must_be_a_mapping(tmp_path: Path) -> None:
    path = tmp_path / "r.yaml"
    path.write_text("- a\n- b\n")
    with pytest.raises(RecipeError, match="must be a mapping"):
        load_recipe(path)


def test_yaml_syntax_error_is_one_line_with_position(tmp_path: Path) -> None:
    path = tmp_path / "r.yaml"
    path.write_text(IVG.read_text() + "\n  - [")
    with pytest.raises(RecipeError) as exc:
        load_recipe(path)
    msg = _one_line(exc)
    assert msg.startswith(f"recipe {path} is not valid YAML: ")
    assert "(line " in msg


BILLION_LAUGHS = textwrap.dedent(
    """\
    a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]
    b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]
    c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]
    d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]
    e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]
    f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]
    g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]
    h: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]
    i: &i [*h,*h,*h,*h,*h,*h,*h,*h,*h]
    """
)


def test_billion_laughs_is_refused_quickly(tmp_path: Path) -> None:
    """9 levels of 9 aliases: 387M strings once expanded. Run in a subprocess with a
    timeout, so a regression fails the test instead of hanging the suite."""
    path = tmp_path / "laughs.yaml"
    path.write_text(BILLION_LAUGHS)
    code = (
        "import sys, time\n"
        "from tio_data.config.recipe import RecipeError, load_recipe\n"
        "t = time.perf_counter()\n"
        "try:\n"
        "    load_recipe(sys.argv[1])\n"
        "except RecipeError as exc:\n"
        "    print(exc)\n"
        "    print(time.perf_counter() - t)\n"
        "    sys.exit(0)\n"
        "sys.exit(1)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(path)],
        capture_output=True,
        text=True,
        timeout=10,
        check=False,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    message, seconds = proc.stdout.splitlines()
    assert message.startswith(f"recipe {path} is refused: anchors and aliases expand to more")
    assert float(seconds) < 1.0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a: &a [*a]\n", "recursive alias"),
        ("a: &a {b: *a}\n", "recursive alias"),
        ("a: " + "[" * 200 + "]" * 200 + "\n", "nested deeper than 64 levels"),
        (
            "a0: &a0 [x]\n" + "".join(f"a{i}: &a{i} [*a{i - 1}]\n" for i in range(1, 70)),
            "aliases expand to nesting deeper than 64 levels",
        ),
        ("a: 1\n" * 2, "duplicate key 'a'"),
    ],
)
def test_yaml_limits(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "r.yaml"
    path.write_text(text)
    with pytest.raises(RecipeError, match=message) as exc:
        load_recipe(path)
    assert _one_line(exc).startswith(f"recipe {path} is refused: ")


def test_ordinary_anchors_merges_and_dates_load(tmp_path: Path) -> None:
    """Anchors within the limits are fine (a task list shared by two splits, merged
    options); a date stays the string it was written as."""
    path = tmp_path / "r.yaml"
    path.write_text(
        textwrap.dedent(
            """\
            name: shared
            description: 2024-01-01
            sources:
              guesswhat: &gw
                adapter: guesswhat
                path: guesswhat
                options: &opts {status: [success]}
              guesswhat_all:
                <<: *gw
                path: guesswhat_all
                options: {<<: *opts, status: [success, failure]}
            splits:
              validation:
                tasks: &t
                  - {source: guesswhat, task: guesswhat_grounding, p: 1}
              test: {tasks: *t}
            """
        )
    )
    r = load_recipe(path)
    assert r.description == "2024-01-01"
    assert r.splits["validation"] == r.splits["test"]
    assert r.sources["guesswhat_all"].adapter == "guesswhat"
    assert r.sources["guesswhat_all"].path == "guesswhat_all"
    assert r.sources["guesswhat_all"].options == {"status": ["success", "failure"]}
    assert len(r.sha256()) == 64


def _device(tmp_path: Path) -> Path:
    return Path("/dev/null")


def _fifo(tmp_path: Path) -> Path:
    path = tmp_path / "fifo.yaml"
    os.mkfifo(path)
    return path


def _directory(tmp_path: Path) -> Path:
    path = tmp_path / "dir.yaml"
    path.mkdir()
    return path


def _too_large(tmp_path: Path) -> Path:
    path = tmp_path / "big.yaml"
    path.write_text(IVG.read_text() + "#" * (1 << 20) + "\n")
    return path


def _not_utf8(tmp_path: Path) -> Path:
    path = tmp_path / "latin1.yaml"
    path.write_bytes(IVG.read_bytes().replace(b"name: ivg", b"name: ivg\ndescription: caf\xe9"))
    return path


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (_device, "is a character device, not a file"),
        (_fifo, "is a FIFO, not a file"),
        (_directory, "is a directory, not a file"),
        (_too_large, "is larger than 1 MiB"),
        (_not_utf8, "is not UTF-8 text (invalid byte at offset"),
    ],
)
def test_recipe_file_that_cannot_be_read(tmp_path: Path, make, message: str) -> None:  # type: ignore[no-untyped-def]
    path = make(tmp_path)
    with pytest.raises(RecipeError) as exc:
        load_recipe(path)
    assert _one_line(exc).startswith(f"recipe {path} {message}")


def test_missing_recipe(tmp_path: Path) -> None:
    with pytest.raises(RecipeError, match="recipe not found"):
        load_recipe(tmp_path / "none.yaml")


@pytest.mark.parametrize(
    ("ns", "multiple", "expected"),
    [
        ([100, 200, 300], 512, [100, 200, 212]),  # 600 -> 512: taken from the last entry
        ([600, 10], 512, [512, 0]),
        ([1024], 512, [1024]),
        ([5, 5], 1, [5, 5]),
        ([0, 0], 512, [0, 0]),
        ([300, 300, 100], 512, [300, 212, 0]),
    ],
)
def test_round_down(ns: list[int], multiple: int, expected: list[int]) -> None:
    from tio_data.pipeline.plan import _round_down  # the plan stage; imported only where needed

    out = _round_down(ns, multiple)
    assert out == expected
    assert sum(out) % multiple == 0
    assert sum(out) == sum(ns) - sum(ns) % multiple


def test_hash64_is_stable_and_separates_parts() -> None:
    from tio_data.pipeline.plan import hash64

    assert hash64(0, "draw", "train", "a", "t", "u") == hash64(0, "draw", "train", "a", "t", "u")
    assert hash64(0, "ab", "c") != hash64(0, "a", "bc")
    # A fixed value: the draws of a published corpus must never change silently.
    assert hash64(0, "draw", "train", "guesswhat", "guesswhat_question", "x") == 4455519924243092641
    assert hash64(0, "draw") == hash64("0", "draw")  # parts are joined as text


def test_exclude_list_forms(tmp_path: Path) -> None:
    r = load_recipe(IVG)
    good = tmp_path / "ids.json"
    good.write_text('["coco.1", "openimages.0cebb6e70884dc6d", "coco.1"]')
    assert load_exclude_list(IVG, r, good) == ["coco.1", "openimages.0cebb6e70884dc6d"]
    bad = tmp_path / "bad.json"
    bad.write_text('{"ids": [1]}')
    with pytest.raises(RecipeError, match="JSON list of global image id strings"):
        load_exclude_list(IVG, r, bad)
    with pytest.raises(RecipeError, match="not found"):
        load_exclude_list(IVG, r, tmp_path / "missing.json")


def test_exclude_list_is_normalized(tmp_path: Path) -> None:
    """Prefix case, OpenImages hex case and COCO leading zeros name the same photo."""
    r = load_recipe(IVG)
    ids = tmp_path / "ids.json"
    ids.write_text(
        '["COCO.000000527572", "coco.527572", "OpenImages.0CEBB6E70884DC6D", " visdial.7 "]'
    )
    assert load_exclude_list(IVG, r, ids) == [
        "coco.527572",
        "openimages.0cebb6e70884dc6d",
        "visdial.7",
    ]


def test_exclude_list_from_the_recipe_is_relative_to_it(tmp_path: Path) -> None:
    path = _edited(tmp_path, "seed: 0", "seed: 0\nexclude_image_ids: eval_ids.json")
    (tmp_path / "eval_ids.json").write_text('["coco.2"]')
    extra = tmp_path / "extra.json"
    extra.write_text('["coco.01"]')
    assert load_exclude_list(path, load_recipe(path), extra) == ["coco.1", "coco.2"]


def test_malformed_exclude_ids_are_an_error(tmp_path: Path) -> None:
    ids = tmp_path / "ids.json"
    ids.write_text('["coco.1", "coco.x", "527572", "openimages.12", "imagenet.5"]')
    with pytest.raises(RecipeError) as exc:
        load_exclude_list(IVG, load_recipe(IVG), ids)
    msg = _one_line(exc)
    assert msg.startswith(f"exclude list {ids} has 4 malformed global image ids (of 5), first: ")
    assert "'coco.x' (expected a non-negative integer id" in msg
    assert "'527572'" in msg and "'openimages.12'" in msg
    assert "imagenet" not in msg  # only the first few are listed


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (_device, "is a character device, not a file"),
        (_fifo, "is a FIFO, not a file"),
        (_directory, "is a directory, not a file"),
        (_not_utf8, "is not UTF-8 text"),
    ],
)
def test_exclude_list_file_that_cannot_be_read(tmp_path: Path, make, message: str) -> None:  # type: ignore[no-untyped-def]
    path = make(tmp_path)
    with pytest.raises(RecipeError) as exc:
        load_exclude_list(IVG, load_recipe(IVG), path)
    assert _one_line(exc).startswith(f"exclude list {path} {message}")


def test_exclude_list_limits(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    r = load_recipe(IVG)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000)
    with pytest.raises(RecipeError, match="is not JSON: nested too deeply"):
        load_exclude_list(IVG, r, deep)
    big = tmp_path / "big.json"
    big.write_text('["coco.1"]')
    monkeypatch.setattr(recipe_module, "MAX_EXCLUDE_BYTES", 4 * recipe_module.MIB)
    assert load_exclude_list(IVG, r, big) == ["coco.1"]
    monkeypatch.setattr(recipe_module, "MAX_EXCLUDE_BYTES", 5)
    with pytest.raises(RecipeError, match=r"is larger than 5 bytes \(10 bytes\)"):
        load_exclude_list(IVG, r, big)


# ---------------------------------------------------------------- extends


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


def _entries(r: recipe_module.Recipe) -> list[tuple[str, str, str, float, int | None]]:
    return [(sp, e.source, e.task, e.p, e.style) for sp, s in r.splits.items() for e in s.tasks]


def test_extends_merges_by_source_and_task(tmp_path: Path) -> None:
    """remove (a whole source, one entry), tasks (replace in place, append), replace: true,
    a new split, settings and nested settings field by field, null evaluation_splits."""
    shutil.copy(IVG, tmp_path / "ivg.yaml")
    path = _write(
        tmp_path / "child.yaml",
        """\
        version: 1
        extends: ivg.yaml
        name: child
        seed: 7
        evaluation_splits: null
        limits: {max_image_bytes: 1000}
        splits:
          train:
            remove:
              - {source: invig}
              - {source: guesswhat, task: guesswhat_question}
            tasks:
              - {source: guesswhat, task: guesswhat_answer, p: 0.5}
              - {source: invig, task: invig_grounding, p: 2.0}
            round_total_to: 1
          validation:
            replace: true
            tasks: [{source: invig, task: invig_grounding, p: 1.0}]
          extra:
            tasks: [{source: guesswhat, task: guesswhat_grounding, p: 0.3, style: 0}]
        """,
    )
    r = load_recipe(path)
    base = load_recipe(IVG)
    assert r.name == "child" and r.seed == 7 and r.description == base.description
    assert r.evaluation_splits is None  # explicit null: every split but train
    assert r.limits.max_image_bytes == 1000
    assert r.limits.max_record_bytes == base.limits.max_record_bytes  # the others kept
    assert r.sources == base.sources
    assert _entries(r) == [
        ("train", "guesswhat", "guesswhat_answer", 0.5, None),  # replaced in place
        ("train", "guesswhat", "guesswhat_grounding", 1.0, None),
        ("train", "invig", "invig_grounding", 2.0, None),  # appended
        ("validation", "invig", "invig_grounding", 1.0, None),
        ("test", "guesswhat", "guesswhat_grounding", 1.0, 0),
        ("test", "invig", "invig_grounding", 1.0, 0),
        ("test", "guesswhat", "guesswhat_answer", 1.0, 0),
        ("test", "invig", "invig_answer", 1.0, 0),
        ("extra", "guesswhat", "guesswhat_grounding", 0.3, 0),
    ]
    assert r.splits["train"].round_total_to == 1
    assert r.splits["validation"].round_total_to == 1  # replace: SplitSpec's defaults
    # unset settings are the base's
    assert r.stop_question == base.stop_question and r.shard == base.shard


def test_extends_chain_hashes_as_the_resolved_recipe(tmp_path: Path) -> None:
    """A extends B extends C; the same recipe written out flat has the same sha256, and
    the resolved recipe carries no trace of how it was spelled."""
    shutil.copy(IVG, tmp_path / "c.yaml")
    _write(
        tmp_path / "sub" / "b.yaml",
        """\
        extends: ../c.yaml
        name: b
        splits:
          train:
            remove: [{source: guesswhat}]
        """,
    )
    a = _write(
        tmp_path / "a.yaml",
        """\
        extends: sub/b.yaml
        name: a
        remove_splits: [validation]
        splits:
          test:
            remove: [{source: invig, task: invig_answer}]
        """,
    )
    flat = IVG.read_text()
    flat = flat.replace("name: ivg", "name: a")
    for line in (
        "      - {source: guesswhat, task: guesswhat_question, p: 1.0}\n",
        "      - {source: guesswhat, task: guesswhat_answer, p: 1.0}\n",
        "      - {source: guesswhat, task: guesswhat_grounding, p: 1.0}\n",
        "      - {source: invig, task: invig_answer, p: 1.0, style: 0}\n",
    ):
        assert line in flat
        flat = flat.replace(line, "", 1)
    start, end = flat.index("  validation:\n"), flat.index("  test:\n")
    flat = flat[:start] + flat[end:]
    (tmp_path / "flat.yaml").write_text(flat)
    resolved, written = load_recipe(a), load_recipe(tmp_path / "flat.yaml")
    assert resolved == written
    assert resolved.sha256() == written.sha256()
    assert "extends" not in resolved.canonical_json()
    assert load_recipe(a, seed=5).seed == 5


def test_extended_exclude_list_is_relative_to_the_file_that_names_it(tmp_path: Path) -> None:
    base = _edited(tmp_path, "seed: 0", "seed: 0\nexclude_image_ids: lists/eval_ids.json")
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "eval_ids.json").write_text('["coco.2"]')
    child = _write(
        tmp_path / "ablations" / "deep" / "child.yaml",
        """\
        extends: ../../r.yaml
        name: child
        """,
    )
    r = load_recipe(child)
    assert r.exclude_image_ids == "../../lists/eval_ids.json"
    assert load_exclude_list(child, r, None) == ["coco.2"]
    # the extending file's own value is relative to it; null removes the base's
    own = _write(tmp_path / "other" / "own.yaml", "extends: ../r.yaml\nname: own\n")
    (tmp_path / "other" / "ids.json").write_text('["coco.3"]')
    own.write_text(own.read_text() + "exclude_image_ids: ids.json\n")
    assert load_exclude_list(own, load_recipe(own), None) == ["coco.3"]
    own.write_text("extends: ../r.yaml\nname: own\nexclude_image_ids: null\n")
    assert load_recipe(own).exclude_image_ids is None
    assert load_recipe(base).exclude_image_ids == "lists/eval_ids.json"


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (
            "splits: {train: {remove: [{source: visdial}]}}",
            "splits.train.remove: source 'visdial' matches no entry of the split (it has: "
            "(guesswhat, guesswhat_answer)",
        ),
        (
            "splits: {test: {remove: [{source: invig, task: invig_question}]}}",
            "splits.test.remove: (invig, invig_question) matches no entry",
        ),
        ("remove_sources: [visdial]", "remove_sources: the base has no source 'visdial'"),
        ("remove_splits: [valid]", "remove_splits: the base has no split 'valid'"),
        (
            "remove_splits: [test]\nsplits: {test: {round_total_to: 2}}",
            "split 'test' is both removed and changed",
        ),
        (
            "splits: {validation: {remove: [{source: invig}, {source: guesswhat}]}}",
            "split 'validation' has no entries left; drop it with remove_splits",
        ),
        ("splits: {new: {round_total_to: 2}}", "splits.new: the base has no such split"),
        ("splits: {new: {remove: [{source: invig}]}}", "the base has no such split to remove"),
        # a removed source must not be named by what is left
        (
            "remove_sources: [invig]\nsplits: {train: {tasks: "
            "[{source: invig, task: invig_answer, p: 1.0}]}}",
            "source 'invig' is not in sources",
        ),
        (
            "remove_sources: [invig]\nsources: {invig: {adapter: invig, path: x}}",
            "source 'invig' is both removed and given in sources",
        ),
        # typed, every key
        ("splits: {train: {remove: [{sorce: invig}]}}", "splits.train.remove.0.sorce: unknown key"),
        (
            "splits: {train: {replace: true, remove: [{source: invig}], tasks: "
            "[{source: invig, task: invig_answer, p: 1.0}]}}",
            "replace: true replaces the whole",
        ),
        ("splits: {train: {replace: true}}", "replace: true needs tasks"),
        (
            "splits: {train: {tasks: [{source: invig, task: invig_answer, p: 1.0}, "
            "{source: invig, task: invig_answer, p: 0.5}]}}",
            "(invig, invig_answer) listed twice",
        ),
        (
            "splits: {train: {tasks: [{source: invig, task: invig_anser, p: 1.0}]}}",
            "unknown task 'invig_anser'",
        ),
        ("seeed: 1", "seeed: unknown key"),
        ("limits: {max_image_byte: 1}", "limits.max_image_byte: unknown key"),
    ],
)
def test_extends_refuses_changes_that_name_nothing(
    tmp_path: Path, changes: str, message: str
) -> None:
    shutil.copy(IVG, tmp_path / "ivg.yaml")
    path = tmp_path / "child.yaml"
    path.write_text(f"extends: ivg.yaml\nname: child\n{changes}\n")
    with pytest.raises(RecipeError) as exc:
        load_recipe(path)
    msg = _one_line(exc)
    assert message in msg
    assert str(path) in msg


def test_extension_needs_a_name_and_a_base(tmp_path: Path) -> None:
    path = _write(tmp_path / "a.yaml", "extends: ivg.yaml\n")
    with pytest.raises(RecipeError, match="name: Field required"):
        load_recipe(path)
    path.write_text("extends: missing.yaml\nname: a\n")
    with pytest.raises(RecipeError) as exc:
        load_recipe(path)
    assert _one_line(exc) == (f"recipe not found: {tmp_path / 'missing.yaml'} (extended by {path})")


def test_extends_cycles_are_an_error(tmp_path: Path) -> None:
    _write(tmp_path / "a.yaml", "extends: b.yaml\nname: a\n")
    _write(tmp_path / "b.yaml", "extends: a.yaml\nname: b\n")
    with pytest.raises(RecipeError, match=r"extends cycle: .*a\.yaml -> .*b\.yaml -> .*a\.yaml"):
        load_recipe(tmp_path / "a.yaml")
    _write(tmp_path / "self.yaml", "extends: ./self.yaml\nname: s\n")
    with pytest.raises(RecipeError, match="extends cycle"):
        load_recipe(tmp_path / "self.yaml")


def test_extends_chain_length_is_capped(tmp_path: Path) -> None:
    shutil.copy(IVG, tmp_path / "r0.yaml")
    n = recipe_module.MAX_EXTENDS_DEPTH
    for i in range(1, n + 1):
        _write(tmp_path / f"r{i}.yaml", f"extends: r{i - 1}.yaml\nname: r{i}\n")
    assert load_recipe(tmp_path / f"r{n - 1}.yaml").name == f"r{n - 1}"
    with pytest.raises(RecipeError, match=f"more than {n} recipes in one extends chain"):
        load_recipe(tmp_path / f"r{n}.yaml")


def test_every_file_of_a_chain_goes_through_the_guarded_loader(tmp_path: Path) -> None:
    laughs = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join(['*' + chr(97 + i)] * 10)}]\n" for i in range(8)
    )
    base = _write(tmp_path / "base.yaml", laughs)
    child = _write(tmp_path / "child.yaml", "extends: base.yaml\nname: c\n")
    with pytest.raises(RecipeError) as exc:
        load_recipe(child)
    msg = _one_line(exc)
    assert msg.startswith(f"recipe {base} is refused: anchors and aliases expand")
    assert msg.endswith(f"(extended by {child})")
    base.write_text(IVG.read_text() + "seed: 1\n")
    with pytest.raises(RecipeError, match="duplicate key 'seed'"):
        load_recipe(child)


def test_the_extension_covers_every_recipe_setting() -> None:
    """A setting added to Recipe or SplitSpec must be given a merge rule here too."""
    handled = {"version", "name", "sources", "splits", *recipe_module._REPLACED}
    handled |= set(recipe_module._MERGED)
    assert set(recipe_module.Recipe.model_fields) == handled
    extension = set(recipe_module.RecipeExtension.model_fields)
    assert handled - {"version", "name", "sources", "splits"} <= extension
    split_settings = set(recipe_module.SplitSpec.model_fields) - {"tasks"}
    assert set(recipe_module.SplitChanges.SETTINGS) == split_settings


def test_the_existence_wording_is_the_recipes_and_is_checked_on_load(tmp_path: Path) -> None:
    """The existence question's wording lives in the recipe (the released prompts have
    none); a template with another field than {category} is an error before any work,
    and the defaults are the task's."""
    from tio_data.prompts.detection import EXISTENCE_DEFAULTS

    base = (REPO / "recipes" / "ivg.yaml").read_text()
    path = tmp_path / "r.yaml"
    path.write_text(
        base + 'existence: {question: "do you see a {category}?", answer_yes: "i do."}\n'
    )
    r = load_recipe(path)
    assert r.existence.templates() == {
        "question": "do you see a {category}?",
        "yes": "i do.",
        "no": "no.",
    }
    default = load_recipe(REPO / "recipes" / "ivg.yaml").existence.templates()
    assert default == dict(EXISTENCE_DEFAULTS)
    for bad in ('"is there a {thing}?"', '"is there a {category"'):
        path.write_text(base + f"existence: {{question: {bad}}}\n")
        with pytest.raises(RecipeError, match=r"existence\.question"):
            load_recipe(path)
