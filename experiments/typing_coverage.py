"""How many functions in src/ are fully annotated: ``python experiments/typing_coverage.py [--min 0.9]``.

A function counts as fully annotated when every parameter but ``self`` / ``cls`` has an annotation and
it declares its return type (``__init__`` excepted). Prints the share and the files with the most
unannotated functions; exits 1 when the share is below ``--min``.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

SOURCE = Path(__file__).resolve().parents[1] / "src" / "sparsecraft"


def fully_annotated(node: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    arguments = node.args
    parameters = [*arguments.posonlyargs, *arguments.args, *arguments.kwonlyargs]
    parameters = [parameter for parameter in parameters if parameter.arg not in ("self", "cls")]
    parameters += [parameter for parameter in (arguments.vararg, arguments.kwarg) if parameter is not None]
    returns_ok = node.returns is not None or node.name == "__init__"
    return returns_ok and all(parameter.annotation is not None for parameter in parameters)


def coverage(root: Path = SOURCE) -> dict[str, tuple[int, int]]:
    """{file relative to the repository: (fully annotated functions, functions)}."""
    counts = {}
    for path in sorted(root.rglob("*.py")):
        functions = [
            node
            for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
        ]
        counts[str(path.relative_to(root.parents[1]))] = (
            sum(map(fully_annotated, functions)),
            len(functions),
        )
    return counts


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--min", type=float, default=0.0, help="fail below this share")
    args = parser.parse_args()
    counts = coverage()
    annotated = sum(done for done, _ in counts.values())
    total = sum(count for _, count in counts.values())
    share = annotated / total
    print(f"{annotated} of {total} functions fully annotated: {share:.1%}")
    for name, (done, count) in sorted(counts.items(), key=lambda item: item[1][0] - item[1][1])[:15]:
        if done < count:
            print(f"  {name}: {done} of {count}")
    return 0 if share >= args.min else 1


if __name__ == "__main__":
    sys.exit(main())
