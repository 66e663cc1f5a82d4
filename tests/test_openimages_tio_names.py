"""TiO's absent categories (issue 15, items 3-4): the 601 names TiO draws from, the demo's
class lists, the absent category of ``openimages_detection`` / ``openimages_existence``
always among TiO's names and never the image's own class, samples on the real box CSV
reproducible by (a transcription of) TiO's code, the existence question's article, and a
class list without display names refused through the CLI."""

from __future__ import annotations

import csv
import hashlib
import random
import re
from pathlib import Path

import pytest
from cli_runs import run_cli, trimmed_recipe
from PIL import Image
from test_prompts_tio_reference import reference_detection

from tio_data.adapters import get_adapter
from tio_data.adapters.base import ReadContext
from tio_data.adapters.openimages import OpenImagesSetupError
from tio_data.config.recipe import ExistenceSpec, SourceSpec
from tio_data.core.openimages_classes import DATA_FILE, tio_classes, tio_names
from tio_data.core.schema import Detection, ImageRef, ObjectAnn, Provenance
from tio_data.demo.openimages import LABELS, V7_NAMES, write_openimages
from tio_data.demo.writers import _Run
from tio_data.prompts import Draw, RenderOptions, get_task
from tio_data.prompts.articles import indefinite_article
from tio_data.prompts.detection import TICKETS, spoken

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    """``../shared`` beside the checkout (from a git worktree: beside its main checkout)."""
    candidates = [REPO.parent / "shared"]
    git = REPO / ".git"
    if git.is_file():  # a worktree: "gitdir: <main>/.git/worktrees/<name>"
        gitdir = Path(git.read_text().split(":", 1)[1].strip())
        candidates.append(gitdir.parents[2].parent / "shared")
    return next((c for c in candidates if c.is_dir()), candidates[0])


REAL = shared_dir() / "real-samples" / "openimages"
OFFICIAL = REAL / "class-descriptions-boxable.csv"
needs_real = pytest.mark.skipif(not OFFICIAL.is_file(), reason=f"no real samples at {REAL}")

# The official boxable class list (V5, used by V6), as published: 12,011 bytes.
OFFICIAL_SHA256 = "2fa47fb1b87e71c90b9fbee2dc1184eb8c59601bb811ea4424b200653cedff8e"
# TiO's set: sha256 of its 601 names (known_cates in TiO's prompt.py), sorted, "\n"-joined.
TIO_NAMES_SHA256 = "9efb2a563648df003ffd1407c50b0fdb3be0b99cb6fabb66d91126b4dee30592"
DETECTION = get_task("openimages_detection")
EXISTENCE = get_task("openimages_existence")
SPOKEN_TIO = frozenset(spoken(n).lower() for n in tio_names())
ABSENT_DETECTION = re.compile(r"#instruction: how many (.+) are there\? where are they located\?")
ABSENT_EXISTENCE = re.compile(r"#instruction: is there an? (.+)\?\n")


# --------------------------------------------------------------------------- the names


def test_tios_names_are_held() -> None:
    names = tio_names()
    assert len(names) == len(set(names)) == len(tio_classes()) == 601
    assert hashlib.sha256("\n".join(names).encode()).hexdigest() == TIO_NAMES_SHA256
    assert {"Jaguar (Animal)", "Organ (Musical Instrument)", "Kitchen & dining room table"} <= set(
        names
    )
    assert "Jaguar" not in names and not any("/" in n for n in names)


@needs_real
def test_the_package_data_is_the_official_lists_names() -> None:
    """The package data holds the official file's facts (label ids and display names, in
    its order), not its bytes; the file in ../shared is the published one."""
    assert hashlib.sha256(OFFICIAL.read_bytes()).hexdigest() == OFFICIAL_SHA256
    with OFFICIAL.open(newline="", encoding="utf-8") as fh:
        rows = [(label, name) for label, name in csv.reader(fh)]
    assert rows == list(tio_classes().items())
    packaged = (REPO / "tio_data" / "core" / DATA_FILE).read_bytes()
    assert packaged != OFFICIAL.read_bytes()


# --------------------------------------------------------------------------- the demo


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("oi-names") / "demo"
    write_openimages(_Run(root, 0), 1, False, [])
    return root


def test_demo_class_lists_use_the_real_names(demo: Path) -> None:
    v6 = (demo / "openimages" / "class-descriptions-boxable.csv").read_bytes()
    assert hashlib.sha256(v6).hexdigest() == OFFICIAL_SHA256  # the official file, rebuilt
    assert all(tio_classes()[label] == name for name, label in LABELS.items())
    v7 = (demo / "variants/openimages-v7/oidv7-class-descriptions-boxable.csv").read_text()
    rows = dict(line.split(",", 1) for line in v7.splitlines()[1:])
    assert rows.keys() == tio_classes().keys()
    assert {label for label, name in rows.items() if tio_classes()[label] != name} == set(V7_NAMES)


def adapter(root: Path, path: str = "openimages", **options: object):
    spec = SourceSpec(adapter="openimages", path=path, images="openimages", options=options)
    return get_adapter("openimages")("openimages", spec, root)


def records_of(a, root: Path) -> list[Detection]:
    ctx = ReadContext(sources_root=root, images_dir=root / ".embedded")
    return [i for f in a.discover() for i in a.read(f, ctx) if isinstance(i, Detection)]


def options_of(a) -> RenderOptions:
    """What the build gives the renderers for this source (pipeline/context.py)."""
    return RenderOptions(
        vocabularies={"openimages": a.vocabulary()},
        category_aliases={"openimages": a.category_aliases()},
    )


def absent_names(record: Detection, options: RenderOptions, seeds: int = 12) -> list[str]:
    """The absent category of every absent draw of both tasks: expanded, and drawn."""
    names = []
    for task, style, pattern in (
        (DETECTION, 4, ABSENT_DETECTION),
        (EXISTENCE, 1, ABSENT_EXISTENCE),
    ):
        draws = [d for d in task.expand(record) if d.style == style]
        rngs = [random.Random(f"{record.uid}:{s}") for s in range(seeds)]
        draws += [task.draw(record, rng, style=style) for rng in rngs]
        for d in draws:
            m = pattern.search(task.render(record, d, options).src_text)
            assert m is not None
            names.append(m.group(1))
    return names


def own_names(record: Detection, options: RenderOptions) -> set[str]:
    aliases = options.category_aliases.get(record.source, {})
    own = {o.category for o in record.objects}
    return {spoken(c).lower() for c in own | {aliases[c] for c in own if c in aliases}}


@pytest.mark.parametrize("path", ["openimages", "variants/openimages-v7", "variants/openimages-v5"])
def test_every_absent_category_is_tios_and_not_the_images(demo: Path, path: str) -> None:
    a = adapter(demo, path)
    options = options_of(a)
    records = records_of(a, demo)
    assert len(records) == 56
    seen = set()
    for record in records:
        for name in absent_names(record, options):
            assert name in SPOKEN_TIO and name not in own_names(record, options)
            seen.add(name)
    assert len(seen) > 300  # drawn among ~600 names (TiO's), not among a short list


def detection(categories: list[str]) -> Detection:
    image = ImageRef(
        global_id="openimages.0123456789abcdef",
        width=100,
        height=100,
        path="openimages/train/0123456789abcdef.jpg",
        sha256="0" * 64,
        format="JPEG",
        mode="RGB",
    )
    objects = [
        ObjectAnn(id=str(i), category=c, box=(10.0 * i, 10.0, 10.0 * i + 8, 30.0))
        for i, c in enumerate(categories)
    ]
    return Detection(
        source="openimages",
        split="train",
        record_id="0123456789abcdef",
        image=image,
        objects=objects,
        provenance=Provenance(file="x.csv", line=2),
    )


def test_a_v7_name_keeps_tios_name_of_the_same_class_out(demo: Path) -> None:
    """An image with V7's Ball (Object) never gets TiO's Ball as its absent category: every
    one of the 600 absent names, swept by ticket, is another class."""
    a = adapter(demo, "variants/openimages-v7")
    options = options_of(a)
    record = detection(["Ball (Object)", "Person"])
    n = 601 - 2
    tickets = [((2 * i + 1) * TICKETS) // (2 * n) for i in range(n)]
    names = [DETECTION.render(record, Draw(4, choice=(t,)), options).tgt_text for t in tickets]
    assert len(set(names)) == n
    assert " there is no ball." not in names and " there is no person." not in names
    assert " there is no ball (object)." not in names


def test_the_class_list_option_keeps_the_sources_list(tmp_path: Path) -> None:
    oi = tmp_path / "openimages"
    (oi / "train").mkdir(parents=True)
    (oi / "class-descriptions-boxable.csv").write_text(
        "/m/01g317,Person\n/m/0jwn_,Pomegranate\n/m/0zz1,Bottle/jar\n"
    )
    record = detection(["Person"])
    assert adapter(tmp_path).vocabulary() == tio_names()
    source_list = options_of(adapter(tmp_path, absent_categories="class_list"))
    assert set(absent_names(record, source_list, seeds=40)) == {"pomegranate", "bottle or jar"}
    with pytest.raises(OpenImagesSetupError, match="must be one of tio, class_list"):
        adapter(tmp_path, absent_categories="coco")


# --------------------------------------------------------------------------- the real sample


@needs_real
def test_real_box_csv_samples_are_reproducible_by_tios_code(tmp_path: Path) -> None:
    """On the real test box CSV with the official class list, every draw of
    ``openimages_detection`` (expanded and random) renders exactly what the transcription
    of TiO's code renders with TiO's 601 names as ``known_cates``."""
    with (REAL / "test-annotations-bbox.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    per_image: dict[str, int] = {}
    for r in rows:
        per_image[r["ImageID"]] = per_image.get(r["ImageID"], 0) + 1
    chosen = sorted(per_image, key=lambda k: (-per_image[k], k))[:40]
    oi = tmp_path / "openimages"
    (oi / "test").mkdir(parents=True)
    (oi / "test-annotations-bbox.csv").write_bytes(
        (REAL / "test-annotations-bbox.csv").read_bytes()
    )
    (oi / "class-descriptions-boxable.csv").write_bytes(OFFICIAL.read_bytes())
    for key in chosen:
        Image.new("RGB", (320, 240), (90, 90, 90)).save(oi / "test" / f"{key}.jpg")
    a = adapter(tmp_path)
    options = options_of(a)
    records = records_of(a, tmp_path)
    assert sorted(r.record_id for r in records) == sorted(chosen)
    checked = 0
    for record in records:
        assert {o.category for o in record.objects} <= set(tio_names())
        draws = DETECTION.expand(record) + [
            DETECTION.draw(record, random.Random(f"{record.uid}:{s}")) for s in range(8)
        ]
        for draw in draws:
            r = DETECTION.render(record, draw, options)
            assert (r.src_text, r.tgt_text) == reference_detection(record, draw, tio_names())
            checked += 1
        for name in absent_names(record, options, seeds=4):
            assert name in SPOKEN_TIO and name not in own_names(record, options)
    assert checked > 800


# --------------------------------------------------------------------------- the article

# TiO's 601 names that take "an" (checked by hand); every other takes "a".
AN_NAMES = frozenset({
    "Accordion", "Adhesive tape", "Aircraft", "Airplane", "Alarm clock", "Alpaca", "Ambulance",
    "Animal", "Ant", "Antelope", "Apple", "Armadillo", "Artichoke", "Auto part", "Axe", "Eagle",
    "Earrings", "Egg (Food)", "Elephant", "Envelope", "Eraser", "Ice cream", "Indoor rower",
    "Infant bed", "Insect", "Invertebrate", "Ipod", "Isopod", "Oboe", "Office building",
    "Office supplies", "Orange", "Organ (Musical Instrument)", "Ostrich", "Otter", "Oven", "Owl",
    "Oyster", "Umbrella",
})  # fmt: skip


def test_the_article_of_each_of_tios_names() -> None:
    assert {n for n in tio_names() if indefinite_article(n) == "an"} == AN_NAMES
    assert indefinite_article("Unicycle") == "a" and indefinite_article("Human eye") == "a"


@pytest.mark.parametrize(
    ("name", "article"),
    [
        ("apple", "an"), ("dog", "a"), ("umbrella", "an"), ("hour glass", "an"),
        ("honest man", "an"), ("heir", "an"), ("house", "a"), ("unicorn", "a"),
        ("uninvited guest", "an"), ("European car", "a"), ("ewe", "a"), ("one-way sign", "a"),
        ("ukulele", "a"), ("urinal", "a"), ("urn", "an"), ("user", "a"), ("usher", "an"),
        ("Elephant", "an"), ("", "a"),
    ],
)  # fmt: skip
def test_the_article_rule(name: str, article: str) -> None:
    assert indefinite_article(name) == article


def test_the_existence_question_reads_as_english() -> None:
    record = detection(["Apple", "Dog", "Umbrella"])
    options = RenderOptions(
        vocabularies={"openimages": tio_names()},
        extra={"existence": ExistenceSpec().templates()},
    )
    questions = [EXISTENCE.render(record, Draw(0, choice=(c,)), options).src_text for c in range(3)]
    assert [q.split("\n")[1] for q in questions] == [
        "#instruction: is there an apple?",
        "#instruction: is there a dog?",
        "#instruction: is there an umbrella?",
    ]
    # the recipe's wording still decides; {article} is there to be used or not
    own = ExistenceSpec(
        question="does the image show {article} {category}?", answer_no="no {category}."
    )
    fixed = ExistenceSpec(question="is there a {category}?")
    for spec, question in ((own, "does the image show an apple?"), (fixed, "is there a apple?")):
        opts = RenderOptions(
            vocabularies=options.vocabularies, extra={"existence": spec.templates()}
        )
        r = EXISTENCE.render(record, Draw(0, choice=(0,)), opts)
        assert r.src_text.split("\n")[1] == f"#instruction: {question}"
    with pytest.raises(ValueError, match=r"may only use \{category\} and \{article\}"):
        ExistenceSpec(question="is there {a} {category}?")


# --------------------------------------------------------------------------- a bad class list


@pytest.mark.slow
def test_a_class_list_of_label_ids_is_one_error_naming_the_file(demo: Path, tmp_path: Path) -> None:
    """Display names that are the label ids (e.g. the first column written twice): today's
    prompts would say "how many or m or 04dr76w are there?"; now an error, exit 2."""
    import shutil

    root = tmp_path / "sources"
    shutil.copytree(demo / "openimages", root / "openimages")
    path = root / "openimages" / "class-descriptions-boxable.csv"
    labels = [line.split(",")[0] for line in path.read_text().splitlines()]
    path.write_text("".join(f"{label},{label}\n" for label in labels))
    recipe = trimmed_recipe(tmp_path, "openimages")
    proc = run_cli("plan", "--recipe", str(recipe), "--sources", str(root), "--no-progress")
    assert proc.returncode == 2
    (line,) = [x for x in proc.stderr.splitlines() if x.strip()]
    assert line.startswith("error: ") and str(path) in line
    assert "row 1: its DisplayName is a label id" in line
