"""Regenerate the preset YAML files under configs/ from the code presets (one file per preset).

    python scripts/write_preset_configs.py           # write configs/ndp/*.yaml and configs/diffpcr/*.yaml
    python scripts/write_preset_configs.py --check   # exit 1 naming every stale, missing or extra file

configs/ndp/<name>.yaml is a pipeline config (``nonrigid run --config ...``) whose backend section is NDP preset
<name> (``ndp.config.preset_yaml``); configs/diffpcr/<name>.yaml spells out every field of Diff-PCR preset <name>
for ``nonrigid train --config ...`` (``diffpcr.config.preset_yaml``). tests/nonrigid/test_presets.py runs the check.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def expected_files() -> dict[str, str]:
    """{path relative to configs/: text} of every generated preset file."""
    from diffpcr import config as diffpcr_config
    from ndp import config as ndp_config

    files = {f"ndp/{name}.yaml": ndp_config.preset_yaml(name) for name in ndp_config.PRESETS}
    files.update({f"diffpcr/{name}.yaml": diffpcr_config.preset_yaml(name) for name in diffpcr_config.PRESETS})
    return files


def stale_files(configs: Path) -> list[str]:
    """The generated files under ``configs`` that differ from the code, are missing, or have no preset."""
    files = expected_files()
    bad = [rel for rel, text in files.items()
           if not (configs / rel).is_file() or (configs / rel).read_text(encoding="utf-8") != text]
    for folder in sorted({rel.split("/")[0] for rel in files}):
        bad += [f"{folder}/{p.name} (no such preset)" for p in sorted((configs / folder).glob("*.yaml"))
                if f"{folder}/{p.name}" not in files]
    return bad


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python scripts/write_preset_configs.py",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 when a file is out of date")
    parser.add_argument("--configs", default=str(REPO / "configs"), help="the configs folder (default: the repo's)")
    args = parser.parse_args(argv)
    configs = Path(args.configs)
    if args.check:
        bad = stale_files(configs)
        for rel in bad:
            print(f"stale: configs/{rel}", file=sys.stderr)
        return 1 if bad else 0
    for rel, text in expected_files().items():
        path = configs / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
            print(f"wrote configs/{rel}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
