"""The paper's tables as data (``sparsecraft.eval.published``) and ``sparsecraft.report --table``."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from sparsecraft import report
from sparsecraft.eval import published

REPO = Path(__file__).resolve().parents[1]
TEX = REPO.parent / "shared" / "paper" / "sparsecraft.tex"
ABLATION_DIR = REPO / "conf" / "ablation"
UNSET = object()


# ------------------------------------------------------------------ helpers: the .tex and the configs
def tex_rows(tex: str, label: str) -> list[list[str]]:
    """The cleaned cells of every row of the tabular just before ``\\label{label}``."""
    end = tex.index(f"\\label{{{label}}}")
    start = tex.rindex("\\begin{tabular}", 0, end)
    body = tex[start : tex.index("\\end{tabular}", start)]
    body = re.sub(r"\\begin\{tabular\}\{[^}]*\}", "", body)
    body = re.sub(r"(?<!\\)%[^\n]*", "", body)  # LaTeX comments (the rows end in %\cline{17-17})
    rows = []
    for line in body.split("\\\\"):
        cells = [clean_cell(cell) for cell in line.split("&")]
        if any(cells):
            rows.append(cells)
    return rows


def clean_cell(cell: str) -> str:
    """A cell without citations, font commands, rules; Taylor / colour losses written as L_tay(p)."""
    cell = re.sub(r"~?\\cite\{[^}]*\}", "", cell)
    cell = re.sub(r"\\(hline|cline\{[^}]*\})", "", cell)
    cell = re.sub(r"\$\\mathcal\{L_\{\\text\{(\w+)\}\}\}\(\\mathbf\{(\w)\}\)\$", r"L_\1(\2)", cell)
    while re.search(r"\\(textbf|underline|textit)\{", cell):
        cell = re.sub(r"\\(textbf|underline|textit)\{([^{}]*)\}", r"\2", cell)
    return " ".join(cell.split())


def numbers(cells: list[str]) -> tuple[float, ...]:
    return tuple(float(cell) for cell in cells)


def method_name(cell: str) -> str:
    return published.SPARSECRAFT if cell == "Ours (SparseCraft)" else cell


@pytest.fixture(scope="module")
def tex() -> str:
    if not TEX.is_file():
        pytest.skip(f"no paper source at {TEX}")
    return TEX.read_text()


def load_config(path: Path) -> dict:
    """A config file as a plain dict, interpolations unresolved."""
    try:
        return OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    except yaml.YAMLError as error:
        pytest.fail(f"{path} is not valid YAML, so Hydra cannot compose it: {error}".replace("\n", " "))


def final_weight(node: dict) -> float:
    """The weight a loss schedule ends at (constant or linear)."""
    return float(node.get("end_value", node.get("value", 0.0)))


def active_losses(ablation: str) -> frozenset[str]:
    """The MVS losses an ablation config switches on: the system defaults overlaid by the config."""
    system = load_config(REPO / "conf" / "system" / "sparsecraft.yaml")["losses"]
    choice = load_config(ABLATION_DIR / f"{ablation}.yaml")
    overrides = (choice.get("system") or {}).get("losses") or {}
    names = ("taylor_p", "taylor_q", "mvs_colour", "sdf_zero", "normal")
    return frozenset(name for name in names if final_weight({**system[name], **overrides.get(name, {})}) > 0)


def progressive(ablation: str) -> bool:
    """Whether an ablation config keeps the progressive hash encoding (no start_level override)."""
    choice = load_config(ABLATION_DIR / f"{ablation}.yaml")
    levels = ((choice.get("callbacks") or {}).get("progressive") or {}).get("sdf_levels") or {}
    return "start_level" not in levels


LOSS_TOKENS = {
    "L_tay(p)": "taylor_p",
    "L_tay(q)": "taylor_q",
    "L_col(p)": "mvs_colour",
    "SDF loss": "sdf_zero",
    "Normal loss": "normal",
}


# ------------------------------------------------------------------ published numbers vs the .tex
def test_recon_table_matches_the_tex(tex):
    rows = [row for row in tex_rows(tex, "tab:reconstruction_comparison") if row[0] != "Scan"]
    parsed = {method_name(row[0]): numbers(row[1:]) for row in rows}
    assert [row.method for row in published.DTU_RECON] == list(parsed)
    header = tex_rows(tex, "tab:reconstruction_comparison")[0]
    assert tuple(int(cell) for cell in header[1:16]) == published.DTU_RECON_SCANS
    for row in published.DTU_RECON:
        assert (*row.chamfer, row.mean) == parsed[row.method], row.method


def test_nvs_table_matches_the_tex(tex):
    rows = [row for row in tex_rows(tex, "tab:novelview_comparison") if re.fullmatch(r"[\d.]+", row[-1])]
    parsed = {method_name(row[0]): numbers(row[1:]) for row in rows}
    assert [row.method for row in published.DTU_NVS] == list(parsed)
    for row in published.DTU_NVS:
        assert (*row.psnr, *row.ssim, *row.lpips, *row.average) == parsed[row.method], row.method


def test_loss_ablation_numbers_match_the_tex(tex):
    rows = {row[0]: row[1:] for row in tex_rows(tex, "tab:ablation_chamfer")}
    columns = published.ABLATION_LOSSES
    assert numbers(rows["Chamfer $\\downarrow$"]) == tuple(column.chamfer for column in columns)
    assert numbers(rows["PSNR $\\uparrow$"]) == tuple(column.psnr for column in columns)
    assert numbers(rows["LPIPS $\\downarrow$"]) == tuple(column.lpips for column in columns)


def test_progressive_ablation_numbers_match_the_tex(tex):
    rows = {row[0]: row[1:] for row in tex_rows(tex, "tab:prog_psnr")}
    columns = published.ABLATION_PROGRESSIVE
    assert numbers(rows["Chamfer $\\downarrow$"]) == tuple(column.chamfer for column in columns)
    assert numbers(rows["PSNR $\\uparrow$"]) == tuple(column.psnr for column in columns)


def test_taylor_ablation_matches_the_tex(tex):
    rows = [row for row in tex_rows(tex, "tab:taylor_chamfer") if row[0] != "Applied losses"]
    assert [(row[0], float(row[1])) for row in rows] == [
        (column.label, column.chamfer) for column in published.ABLATION_TAYLOR
    ]


def paper_marks(tex: str, table: str) -> list[tuple[str, frozenset[str], bool | None]]:
    """Per published column: (its config, the MVS losses the paper applies, whether it uses the
    progressive encoding; None where the table does not say)."""
    label, columns = published.ABLATION_TABLES[table]
    if table == "ablation_taylor":  # the row label names the losses
        return [
            (c.ablation, frozenset(loss for token, loss in LOSS_TOKENS.items() if token in c.label), None)
            for c in columns
        ]
    rows = {row[0]: row[1:] for row in tex_rows(tex, label)}
    marks = []
    for index, column in enumerate(columns):
        if table == "ablation_losses":  # one x row per loss
            tokens = ("L_tay(p)", "L_tay(q)", "L_col(p)")
            losses = frozenset(LOSS_TOKENS[token] for token in tokens if "\\times" in rows[token][index])
            marks.append((column.ablation, losses, None))
        else:  # "All losses" and "Prog. Enc." rows
            all_losses = "\\times" in rows["All losses"][index]
            losses = frozenset({"taylor_p", "taylor_q", "mvs_colour"} if all_losses else ())
            marks.append((column.ablation, losses, "\\times" in rows["Prog. Enc."][index]))
    return marks


@pytest.mark.parametrize("table", sorted(published.ABLATION_TABLES))
def test_each_ablation_config_switches_on_what_the_paper_marks(tex, table):
    for ablation, losses, uses_progressive in paper_marks(tex, table):
        assert active_losses(ablation) == losses, ablation
        if uses_progressive is not None:
            assert progressive(ablation) == uses_progressive, ablation


def test_each_published_ablation_column_maps_to_exactly_one_config():
    configs = {path.stem for path in ABLATION_DIR.glob("*.yaml")}
    sizes = {"ablation_losses": 7, "ablation_progressive": 4, "ablation_taylor": 4}
    for table, (_, columns) in published.ABLATION_TABLES.items():
        names = [column.ablation for column in columns]
        assert len(names) == sizes[table] and len(set(names)) == len(names), table
        assert set(names) <= configs, table
    # The report has one row per published column, each labelled with its config once.
    for table, (_, columns) in published.ABLATION_TABLES.items():
        rows = report.ablation_table(table, []).rows
        assert [row["ablation"] for row in rows] == [column.ablation for column in columns]


# ------------------------------------------------------------------ fake run folders
def make_run(
    parent: Path,
    folder: str,
    metrics: dict,
    *,
    views="dtu_recon_set0",
    experiment="dtu_3view",
    scan=UNSET,
    root=None,
    ablation="full",
) -> Path:
    """A run folder as run.py and Hydra leave it: metrics.json, .hydra/config.yaml, .hydra/hydra.yaml."""
    run = parent / folder
    (run / ".hydra").mkdir(parents=True)
    (run / "metrics.json").write_text(json.dumps(metrics))
    data = {"root": root, "views": views}
    if scan is not UNSET:
        data["scan"] = scan
    # Hydra keeps interpolations unresolved; one that only resolves inside Hydra must not trouble the report.
    config = {"name": experiment, "data": data, "paths": {"output_dir": "${hydra:runtime.output_dir}"}}
    OmegaConf.save(OmegaConf.create(config), run / ".hydra" / "config.yaml")
    choices = {"hydra": {"runtime": {"choices": {"ablation": ablation, "debug": None}}}}
    OmegaConf.save(OmegaConf.create(choices), run / ".hydra" / "hydra.yaml")
    return run


def nvs_metrics(psnr: float, ssim: float, lpips: float | None, average: float | None = None) -> dict:
    metrics = {"test/masked_psnr": psnr, "test/masked_ssim": ssim}
    if lpips is None:
        metrics["test/lpips_unavailable"] = "no LPIPS-VGG weights in ~/.cache/sparsecraft"
    else:
        metrics |= {"test/masked_lpips": lpips, "test/masked_average": average}
    return metrics


def test_recon_table_means_runs_per_scan_and_scans_present(tmp_path, capsys):
    make_run(tmp_path, "s24_set0", {"dtu/overall": 1.0}, scan=24)
    make_run(tmp_path, "s24_set1", {"dtu/overall": 2.0}, scan=24, views="dtu_recon_set1")
    # An old run: no data.scan, the scan comes from data.root.
    make_run(tmp_path, "s37_set0", {"dtu/overall": 3.0}, root="/data/dtu/scan37")
    make_run(tmp_path, "s24_none", {"dtu/overall": 9.0}, scan=24, ablation="none")  # not the method
    out = tmp_path / "tables" / "recon.v1"
    assert report.main([str(tmp_path), "--table", "dtu_recon", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    payload = json.loads((tmp_path / "tables" / "recon.v1.json").read_text())
    assert (tmp_path / "tables" / "recon.v1.md").read_text() == printed.removesuffix("\n")
    ours, sparsecraft, colmap, best = payload["rows"]
    assert ours["24"] == pytest.approx(1.5) and ours["37"] == pytest.approx(3.0) and ours["40"] is None
    assert ours["mean"] == pytest.approx(2.25)
    assert sparsecraft["mean"] == 1.04 and colmap["mean"] == 1.52
    assert best["24"] == {"value": 0.9, "methods": ["COLMAP"]}
    assert "1.04" in printed and "1.52" in printed and "0.90 (COLMAP)" in printed
    assert "mean over 2 of 15 scans" in printed
    assert "24: 2 runs (dtu_recon_set0, dtu_recon_set1)" in printed
    assert "| ours | 1.50 | 3.00 | — |" in printed


def test_nvs_table_best_baseline_and_our_means(tmp_path):
    make_run(
        tmp_path,
        "a",
        nvs_metrics(20.0, 0.8, 0.1, 0.08),
        scan=8,
        views="dtu_nvs_3",
        experiment="dtu_nvs_3view",
    )
    make_run(
        tmp_path,
        "b",
        nvs_metrics(22.0, 0.9, 0.2, 0.06),
        scan=21,
        views="dtu_nvs_3",
        experiment="dtu_nvs_3view",
    )
    table = report.build_table("dtu_nvs", [tmp_path])
    ours, sparsecraft, best = table.rows
    assert best["psnr_3"] == report.Best(19.92, ("FreeNerf",))
    assert best["lpips_6"] == report.Best(0.098, ("FlipNerf",))  # lowest wins for LPIPS
    assert sparsecraft["psnr_3"] == 20.55
    assert ours["psnr_3"] == pytest.approx(21.0) and ours["average_3"] == pytest.approx(0.07)
    assert ours["psnr_6"] is None
    assert "| ours | 21.00 | — | — |" in report.table_markdown(table)


def test_nvs_table_without_lpips_prints_na_and_the_reason_once(tmp_path, capsys):
    for scan in (8, 21):
        metrics = nvs_metrics(20.0, 0.8, None)
        make_run(tmp_path, f"s{scan}", metrics, scan=scan, views=3, experiment="dtu_nvs_3view")
    assert report.main([str(tmp_path), "--table", "dtu_nvs"]) == 0
    printed = capsys.readouterr().out
    ours_line = next(line for line in printed.splitlines() if line.startswith("| ours |"))
    assert ours_line.split(" | ")[7] == "n/a" and ours_line.split(" | ")[10] == "n/a"  # LPIPS, Average 3v
    assert printed.count("no LPIPS-VGG weights in ~/.cache/sparsecraft") == 1


def test_ablation_table_uses_each_choice_and_labels_synthetic_units(tmp_path):
    make_run(tmp_path, "full", {"mesh/overall": 0.02, "test/psnr": 20.0}, experiment="demo", ablation="full")
    make_run(tmp_path, "full2", {"mesh/overall": 0.04, "test/psnr": 22.0}, experiment="demo", ablation="full")
    make_run(tmp_path, "tay_pq", {"dtu/overall": 1.2, "test/masked_psnr": 19.0}, scan=24, ablation="tay_pq")
    table = report.build_table("ablation_losses", [tmp_path])
    rows = {row["ablation"]: row for row in table.rows}
    assert rows["full"]["chamfer_ours"] == pytest.approx(0.03)
    assert rows["full"]["chamfer_unit"] == "fraction of radius"
    assert rows["full"]["psnr_ours"] == pytest.approx(21.0)
    assert rows["tay_pq"]["chamfer_unit"] == "mm" and rows["tay_pq"]["psnr_ours"] == 19.0
    assert rows["col"]["chamfer_ours"] is None
    assert rows["no_progressive_none"]["chamfer_paper"] == 4.11


def test_a_folder_without_usable_runs_exits_2_naming_it(tmp_path, capsys):
    empty, full = tmp_path / "empty", tmp_path / "full"
    empty.mkdir()
    make_run(full, "run", {"dtu/overall": 1.0}, scan=24)
    assert report.main([str(full), str(empty), "--table", "dtu_recon"]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("sparsecraft.report: error:") and str(empty) in error and "dtu/overall" in error
    assert len(error.splitlines()) == 1


def test_the_per_run_report_still_works(tmp_path, capsys):
    make_run(tmp_path, "run", {"mesh/overall": 0.5})
    assert report.main([str(tmp_path), "--out", str(tmp_path / "table")]) == 0
    assert "0.5000" in capsys.readouterr().out
    assert len((tmp_path / "table.csv").read_text().splitlines()) == 2
