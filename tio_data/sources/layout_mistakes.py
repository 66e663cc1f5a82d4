"""The mistakes downloads produce, looked for in the tree before the adapters read it:
an archive not extracted, a folder one level too deep, a refs file of another
``split_by``, a V7 class list beside V6 box files; and, for a source whose files are
missing, where each is published. Each finding carries its fix."""

from __future__ import annotations

from tio_data.adapters.base import ARCHIVE_FOLDERS, Adapter
from tio_data.config.recipe import SourceSpec
from tio_data.sources.catalog import Entry
from tio_data.sources.check_report import Finding
from tio_data.sources.tree_paths import SourcesTree, describe_origin


def layout_mistakes(
    tree: SourcesTree,
    spec: SourceSpec,
    adapter: Adapter,
    cat_name: str | None,
    findings: list[Finding],
) -> None:
    """Every mistake of the tree that concerns one recipe source (appended to
    ``findings``); the caller reports those of shared folders once."""
    unextracted(tree, spec, adapter, cat_name, findings)
    too_deep(tree, adapter, findings)
    if spec.adapter == "refcoco":
        refs_split_by(tree, adapter, findings)
    if spec.adapter == "openimages":
        class_list_version(tree, adapter, findings)


def unextracted(
    tree: SourcesTree,
    spec: SourceSpec,
    adapter: Adapter,
    cat_name: str | None,
    findings: list[Finding],
) -> None:
    """An archive on disk whose content is not: say to extract it, and where."""
    for rel, entry in sorted(tree.archives(spec, adapter, cat_name).items()):
        archive = tree.root / rel
        if not archive.is_file() or entry.archive is None:
            continue
        missing = []
        for p in entry.archive.provides:
            there = tree.root / tree.entry_path(spec, adapter, cat_name, entry, p)
            name = there.name
            if name in ARCHIVE_FOLDERS:
                there = adapter.folder_base(name, there.parent) / name
            if not there.exists():
                missing.append(tree.rel(there) + ("/" if p.endswith("/") else ""))
        base = archive.parent
        if missing:
            findings.append(
                Finding(
                    level="error",
                    path=rel,
                    problem=f"{archive.name} is not extracted ({', '.join(missing)} missing)",
                    fix=f"unzip it in {tree.rel(base)}/: cd {tree.rel(base)} && "
                    f"unzip {archive.name}",
                )
            )


def too_deep(tree: SourcesTree, adapter: Adapter, findings: list[Finding]) -> None:
    """``X/X/`` where ``X/`` was expected: an archive extracted into a folder of its
    own name."""
    bases = [b for b, _ in adapter.documented_bases()]
    for base in dict.fromkeys((*bases, adapter.root, tree.root)):
        for name in sorted(ARCHIVE_FOLDERS):
            outer = base / name
            inner = outer / name
            if inner.is_dir():
                findings.append(
                    Finding(
                        level="error",
                        path=tree.rel(inner) + "/",
                        problem="images one level too deep: "
                        f"found {tree.rel(inner)}/, expected its files in {tree.rel(outer)}/",
                        fix=f"mv {tree.rel(inner)}/* {tree.rel(outer)}/ && rmdir {tree.rel(inner)}",
                    )
                )


def refs_split_by(tree: SourcesTree, adapter: Adapter, findings: list[Finding]) -> None:
    want = adapter.options.get("split_by")
    if want in (None, "auto") or not adapter.root.is_dir():
        return
    present = sorted(p.name[len("refs(") : -len(").p")] for p in adapter.root.glob("refs(*).p"))
    if present and want not in present:
        have = ", ".join(f"refs({p}).p" for p in present)
        findings.append(
            Finding(
                level="error",
                path=tree.rel(adapter.root),
                problem=f"{have} present, recipe asks for {want} (options.split_by)",
                fix=f"set options.split_by: {present[0]} (or auto), or add refs({want}).p "
                "from the refer release",
            )
        )


def class_list_version(tree: SourcesTree, adapter: Adapter, findings: list[Finding]) -> None:
    root = adapter.root
    v7 = (root / "oidv7-class-descriptions-boxable.csv").is_file()
    v6_boxes = (root / "oidv6-train-annotations-bbox.csv").is_file() or (
        root / "train-annotations-bbox.csv"
    ).is_file()
    if v7 and v6_boxes and not (root / "class-descriptions-boxable.csv").is_file():
        findings.append(
            Finding(
                level="warning",
                path=tree.rel(root / "oidv7-class-descriptions-boxable.csv"),
                problem="class list is V7, file names V6: the category names are V7's "
                "disambiguated ones (e.g. 'Ball (Object)'), not the V6 names TiO drew from",
                fix="for TiO's names put V6's class-descriptions-boxable.csv there instead",
            )
        )


def missing_entries(
    tree: SourcesTree, spec: SourceSpec, cat_name: str | None, findings: list[Finding]
) -> None:
    """The files of the catalog layout found (the one with most of its files on disk)
    that are not there, each with where it is published. A warning: whether the
    build needs it is the split check's to say (see :func:`_split_findings`)."""
    if cat_name is None:
        return
    by_layout: dict[str, tuple[int, list[tuple[str, Entry]]]] = {}
    for layout in tree.catalog.layouts_of(cat_name):
        present, missing = 0, []
        for entry in tree.catalog.entries_of(cat_name, layout):
            for p in entry.provided:
                rel = tree.rebased(spec, cat_name, p)
                there = tree.root / rel
                name = there.name
                if name in ARCHIVE_FOLDERS and not there.exists():
                    there = there.parent.parent / name  # unzipped beside images/
                if there.exists():
                    present += 1
                else:
                    missing.append((rel, entry))
        by_layout[layout] = (present, missing)
    if not by_layout:
        return
    present, missing = max(by_layout.values(), key=lambda v: v[0])
    if present == 0:
        return
    for rel, entry in missing:
        findings.append(
            Finding(
                level="warning",
                path=rel,
                problem=f"missing ({entry.id} of the catalog)",
                fix=describe_origin(entry),
            )
        )


def missing_fix(
    tree: SourcesTree, spec: SourceSpec, adapter: Adapter, cat_name: str | None
) -> str | None:
    """What to get for a source whose files are missing: its default layout's entries
    (and images) that are not on disk, each with where it is published."""
    if cat_name is None:
        return None
    source = tree.catalog.sources[cat_name]
    wanted = tree.catalog.entries_of(cat_name, source.default_layout)
    wanted += [tree.catalog.entry(i) for i in source.images]
    steps = []
    for entry in wanted:
        if entry.source != cat_name:
            continue  # an image entry: the sample of records says what is missing
        provided = [tree.rebased(spec, cat_name, p) for p in entry.provided]
        if all((tree.root / p).exists() for p in provided):
            continue
        steps.append(f"{', '.join(provided)}: {describe_origin(entry)}")
    return "; ".join(steps) or None
