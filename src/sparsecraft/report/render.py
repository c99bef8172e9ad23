"""The report's output formats: the per-run table as markdown and CSV, and a paper table as markdown (its
cells rounded, its notes listed) and as JSON (unrounded), written beside each other."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from sparsecraft.report.aggregate import Best, PaperTable

EMPTY_CELL = "—"


def format_value(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4f}"
    return "" if value is None else str(value)


def tables(rows: list[tuple[str, dict]], metrics: list[str]) -> tuple[str, str]:
    """(markdown, csv) texts of one row per run."""
    header = ["run", *metrics]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    for label, values in rows:
        cells = [format_value(values.get(metric)) for metric in metrics]
        lines.append("| " + " | ".join([label, *cells]) + " |")
        writer.writerow([label, *cells])
    return "\n".join(lines) + "\n", buffer.getvalue()


def format_cell(value: object, digits: int) -> str:
    """A cell as markdown text: floats at ``digits`` decimals, ``Best`` with its method(s), None as —."""
    if value is None:
        return EMPTY_CELL
    if isinstance(value, Best):
        return f"{value.value:.{digits}f} ({' / '.join(value.methods)})"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def table_markdown(table: PaperTable) -> str:
    """The table as markdown: a title naming the paper's label, the rows, then the notes as a list."""
    lines = [f"### {table.title} (paper: {table.label})", ""]
    lines.append("| " + " | ".join(column.title for column in table.columns) + " |")
    lines.append("|" + "---|" * len(table.columns))
    for row in table.rows:
        cells = [format_cell(row.get(column.key), column.digits) for column in table.columns]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [""] + [f"- {note}" for note in table.notes]
    return "\n".join(lines) + "\n"


def json_cell(value: object) -> object:
    """A cell as JSON: numbers at full precision, ``Best`` as {value, methods}."""
    if isinstance(value, Best):
        return {"value": value.value, "methods": list(value.methods)}
    return value


def table_json(table: PaperTable) -> str:
    """The table's numbers as JSON (the same cells as the markdown, unrounded)."""
    payload = {
        "table": table.name,
        "paper_label": table.label,
        "title": table.title,
        "columns": [{"key": column.key, "title": column.title} for column in table.columns],
        "rows": [{key: json_cell(value) for key, value in row.items()} for row in table.rows],
        "notes": table.notes,
    }
    return json.dumps(payload, indent=2, ensure_ascii=False) + "\n"


def suffixed(prefix: Path, suffix: str) -> Path:
    """``PREFIX`` + ``suffix``, keeping any dot already in the prefix (``table.v2`` -> ``table.v2.md``)."""
    return prefix.with_name(prefix.name + suffix)


def write_table(table: PaperTable, prefix: Path) -> None:
    """``PREFIX.md`` and ``PREFIX.json``, each written through a temporary file and ``os.replace``."""
    from sparsecraft.scene.io import atomic_write_text

    atomic_write_text(suffixed(prefix, ".md"), table_markdown(table))
    atomic_write_text(suffixed(prefix, ".json"), table_json(table))
