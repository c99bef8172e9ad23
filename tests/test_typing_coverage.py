"""At least 90% of the functions in src/ say the types they take and return (counted with ``ast``)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "typing_coverage.py"


def load_script():
    spec = importlib.util.spec_from_file_location("typing_coverage", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_counter_tells_annotated_from_unannotated_functions(tmp_path):
    counter = load_script()
    package = tmp_path / "src" / "pkg"
    package.mkdir(parents=True)
    (package / "a.py").write_text(
        "def typed(x: int, *args: str, **kw: float) -> int: ...\n"
        "def no_return(x: int): ...\n"
        "def one_bare(x: int, y) -> None: ...\n"
        "class C:\n    def __init__(self, x: int): ...\n    def m(self) -> None: ...\n"
    )
    assert counter.coverage(package) == {"src/pkg/a.py": (3, 5)}


def test_ninety_percent_of_src_functions_are_fully_annotated():
    counts = load_script().coverage()
    annotated = sum(done for done, _ in counts.values())
    total = sum(count for _, count in counts.values())
    assert total > 500 and annotated / total >= 0.9, f"{annotated} of {total}"
