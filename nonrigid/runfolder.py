"""The output folder of ``run`` and ``demo``: one run's files, replaced whole.

A rerun into the same ``--out`` must not leave a mix of two runs behind (a stale ``metrics.json``
beside a new ``flow.npy`` when the new pair has no ground truth), and two runs into one folder must
not interleave their files. So :func:`staged_run_folder` has the run write everything into a
hidden sibling folder and then swaps that folder in with one atomic rename: readers see the old
run or the new one, never a mix. While a run works it holds the folder's lock (``.lock``); a
second ``run``/``eval`` into the same folder is refused at once with exit code 2.

A folder that holds anything other than an earlier run's outputs (an ``eval``'s rows, the user's
own files) is refused rather than replaced: swapping it out would delete those files.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import InputError
from .fsutil import _umask, exchange_folders, folder_lock, write_json

__all__ = ["check_replaceable", "staged_run_folder"]


def _earlier_run_names(folder: Path) -> set[str] | None:
    """Names an earlier run wrote into ``folder`` (from its report.json), or None when it is not a run's."""
    try:
        outputs = json.loads((folder / "report.json").read_text())["outputs"]
        names = {Path(str(p)).name for p in outputs.values()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    for name in list(names):  # an .obj's material and texture live beside it (nonrigid.export)
        stem = Path(name).stem
        names |= {f"{stem}.mtl", f"{stem}_texture.png"}
    return names | {"report.json"}


def check_replaceable(folder: str | os.PathLike) -> None:
    """InputError unless ``folder`` is missing, empty (hidden files aside) or holds only an earlier run's files."""
    folder = Path(folder)
    if not folder.exists():
        return
    if not folder.is_dir():
        raise InputError(folder, "exists and is not a folder")
    entries = sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))
    if not entries:
        return
    allowed = _earlier_run_names(folder) or set()
    foreign = [name for name in entries if name not in allowed or (folder / name).is_dir()]
    if foreign:
        raise InputError(folder, f"holds files that are not an earlier run's outputs ({', '.join(foreign[:3])}"
                                 f"{', ...' if len(foreign) > 3 else ''}); a run replaces the whole folder, so "
                                 "pass an empty or new --out")


@contextlib.contextmanager
def staged_run_folder(out: str | os.PathLike) -> Iterator[Path]:
    """Lock ``out``, yield an empty staging folder beside it, and swap it in when the block succeeds.

    On failure ``out`` is untouched and the staging folder is removed. ``report.json`` in the
    staging folder is rewritten so that its ``outputs`` name the final paths.
    """
    out = Path(out).resolve()  # absolute, and the folder a link points to rather than the link
    if out == Path.cwd().resolve() or out in Path.cwd().resolve().parents:
        raise InputError(out, "is the current folder (or holds it); run replaces its --out whole: pass a subfolder")
    with folder_lock(out, "run"):
        check_replaceable(out)
        try:
            stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.staging-", dir=out.parent))
        except OSError as exc:
            raise InputError(out.parent, f"cannot create the staging folder for --out {out.name} here "
                                         f"({exc.strerror or exc}); run writes beside its output folder") from None
        try:
            os.chmod(stage, 0o777 & ~_umask())
            yield stage
            _retarget_report(stage, out)
            check_replaceable(out)  # again: files may have been added while the run worked
            if not exchange_folders(stage, out):  # no atomic exchange here: two renames, old tree kept apart
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
                os.replace(out, old / "run")
                os.replace(stage, out)
                shutil.move(str(old), str(stage))
        finally:
            shutil.rmtree(stage, ignore_errors=True)  # after the swap this holds the earlier run


def _retarget_report(stage: Path, out: Path) -> None:
    report_path = stage / "report.json"
    if not report_path.exists():
        return
    report = json.loads(report_path.read_text())
    if isinstance(report.get("outputs"), dict):
        report["outputs"] = {key: str(out / Path(str(p)).name) for key, p in report["outputs"].items()}
        write_json(report_path, report)
