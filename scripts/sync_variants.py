"""Applies the baseline's shared code to every variant: the inverse of tests/test_variant_structure.py.

Edit pebble_uniform.py, then run this once: each pebble_<variant>.py becomes the baseline with its own module
docstring and the inside of its own banner regions put back, and sac_true_reward.py and pref_ppo.py get the baseline's
version of every top-level function and class they share with it (their own Args, main, ... stay: OWN).

    python scripts/sync_variants.py            # rewrite the variants (prints what changed)
    python scripts/sync_variants.py --check    # exit 1, naming them, if any variant is not in sync
"""

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BASELINE = "pebble_uniform.py"
# each between '<name>: begin' and '<name>: end' banners
REGIONS = ("VARIANT ARGS", "VARIANT: QUERY SELECTION", "VARIANT: REWARD LEARNING", "VARIANT: SAC BATCH")
SAC = "sac_true_reward.py"
# the scripts with a loop of their own, and their own top-level definitions of names the baseline also defines
OWN = {SAC: {"Args", "main"}, "pref_ppo.py": {"Args", "main", "session_schedule"}}


def docstring_end(lines: list, src: str) -> int:
    """The index of the first line after the module docstring."""
    doc = ast.parse(src).body[0]
    if not (isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant) and isinstance(doc.value.value, str)):
        raise ValueError("no module docstring")
    return doc.end_lineno


def region(lines: list, name: str, where: str) -> tuple:
    """(begin, end): the indices of the banner lines of region `name`."""
    begin = [i for i, line in enumerate(lines) if f"{name}: begin" in line]
    end = [i for i, line in enumerate(lines) if f"{name}: end" in line]
    if len(begin) != 1 or len(end) != 1 or begin[0] > end[0]:
        raise ValueError(f"{where}: the banners of region {name!r} are not one begin and one end")
    return begin[0], end[0]


def synced_variant(base_src: str, variant_src: str, where: str) -> str:
    """The baseline's text with the variant's docstring and the inside of the variant's regions (a region the variant
    has no banners for, one the baseline just gained, gets the baseline's inside: the variant does not change it)."""
    base, own = base_src.splitlines(keepends=True), variant_src.splitlines(keepends=True)
    out = own[: docstring_end(own, variant_src)] + base[docstring_end(base, base_src) :]
    for name in REGIONS:
        b0, b1 = region(out, name, BASELINE)
        if not any(f"{name}: begin" in line or f"{name}: end" in line for line in own):
            continue
        v0, v1 = region(own, name, where)
        out = out[: b0 + 1] + own[v0 + 1 : v1] + out[b1:]
    return "".join(out)


def top_level(src: str) -> dict:
    """{name: (first line index, end line index)} of the top-level functions and classes, decorators included."""
    nodes = [n for n in ast.parse(src).body if isinstance(n, (ast.FunctionDef, ast.ClassDef))]
    return {n.name: (min([n.lineno] + [d.lineno for d in n.decorator_list]) - 1, n.end_lineno) for n in nodes}


def synced_sac(base_src: str, sac_src: str, script: str = SAC) -> str:
    """A script of OWN (sac_true_reward.py by default) with each top-level definition it shares with the baseline
    (but its own) replaced by the baseline's."""
    base, sac = base_src.splitlines(keepends=True), sac_src.splitlines(keepends=True)
    base_defs, sac_defs = top_level(base_src), top_level(sac_src)
    shared = sorted((set(base_defs) & set(sac_defs)) - OWN[script], key=lambda n: -sac_defs[n][0])
    for name in shared:  # from the bottom up, so the earlier line numbers stay valid
        (s0, s1), (b0, b1) = sac_defs[name], base_defs[name]
        sac = sac[:s0] + base[b0:b1] + sac[s1:]
    return "".join(sac)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a variant is out of sync")
    args = parser.parse_args()
    base_src = (ROOT / BASELINE).read_text()
    targets = [p for p in sorted(ROOT.glob("pebble_*.py")) if p.name != BASELINE] + [ROOT / name for name in OWN]
    stale = []
    for path in targets:
        src = path.read_text()
        try:
            own = path.name in OWN
            new = synced_sac(base_src, src, path.name) if own else synced_variant(base_src, src, path.name)
        except ValueError as err:
            print(f"{path.name}: {err}", file=sys.stderr)
            return 2
        if new != src:
            stale.append(path.name)
            if not args.check:
                path.write_text(new)
    verb = "out of sync" if args.check else "synced"
    print(f"{verb}: {', '.join(stale)}" if stale else "every variant is in sync with pebble_uniform.py")
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
