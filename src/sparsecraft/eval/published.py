"""The numbers of the SparseCraft paper's tables (ECCV 2024), typed in from its LaTeX source as data.

Each constant names the ``\\label`` of the table it comes from. Method names are the paper's spellings
without the citation ("Ours (SparseCraft)" is ``SPARSECRAFT``). Nothing here is computed: these are the
published values that ``sparsecraft.report --table`` prints beside ours.

The ablation columns are mapped to our ``conf/ablation/<name>.yaml`` choices (``AblationColumn.ablation``);
``tests/test_report_tables.py`` re-parses the .tex and checks every number and each column's loss flags.
"""

from __future__ import annotations

from dataclasses import dataclass

SPARSECRAFT = "SparseCraft"

# tab:reconstruction_comparison: the 15 DTU test scans of the SparseNeuS protocol, in the paper's order.
DTU_RECON_SCANS: tuple[int, ...] = (24, 37, 40, 55, 63, 65, 69, 83, 97, 105, 106, 110, 114, 118, 122)

# The 15 DTU test scans of the RegNeRF / pixelNeRF novel-view protocol. Not in the .tex (it says "15
# scenes"); taken from that protocol, and used only to say how many of them a report covers.
DTU_NVS_SCANS: tuple[int, ...] = (8, 21, 30, 31, 34, 38, 40, 41, 45, 55, 63, 82, 103, 110, 114)

NVS_VIEWS: tuple[int, ...] = (3, 6, 9)
NVS_METRICS: tuple[str, ...] = ("psnr", "ssim", "lpips", "average")
# Direction of each published metric: the paper marks PSNR/SSIM with an up arrow, the others down.
HIGHER_IS_BETTER: dict[str, bool] = {
    "chamfer": False,
    "psnr": True,
    "ssim": True,
    "lpips": False,
    "average": False,
}


def _table_rows(table: str) -> list[tuple[str, list[tuple[float, ...]]]]:
    """The rows of a ``method | numbers | numbers ...`` text table: each method and its cells' numbers.

    The comparison tables are typed as text, one method a line, so that each reads like the paper's row.
    """
    rows = []
    for line in table.strip().splitlines():
        method, *cells = (cell.strip() for cell in line.split("|"))
        rows.append((method, [tuple(float(number) for number in cell.split()) for cell in cells]))
    return rows


@dataclass(frozen=True)
class ReconRow:
    """One method of ``tab:reconstruction_comparison``: DTU 3-view Chamfer distance (mm).

    chamfer: one value per scan, in the order of ``DTU_RECON_SCANS``; mean: the paper's Mean column (as
    printed, not recomputed: the printed means are rounded from unrounded per-scan values).
    """

    method: str
    chamfer: tuple[float, ...]
    mean: float

    def by_scan(self) -> dict[int, float]:
        """Scan number -> Chamfer (mm)."""
        return dict(zip(DTU_RECON_SCANS, self.chamfer, strict=True))


# tab:reconstruction_comparison: method | Chamfer per scan of DTU_RECON_SCANS | Mean.
_DTU_RECON_TABLE = """
COLMAP           | 0.9  2.89 1.63 1.08 2.18 1.94 1.61 1.3  2.34 1.28 1.1  1.42 0.76 1.17 1.14 | 1.52
IDR              | 4.01 6.4  3.52 1.91 3.96 2.36 4.85 1.62 6.37 5.97 1.23 4.73 0.91 1.72 1.26 | 3.39
VolSDF           | 4.03 4.21 6.12 0.91 8.24 1.73 2.74 1.82 5.14 3.09 2.08 4.81 0.6  3.51 2.18 | 3.41
UNISURF          | 5.08 7.18 3.96 5.3  4.61 2.24 3.94 3.14 5.63 3.4  5.09 6.38 2.98 4.05 2.81 | 4.39
NeuS             | 4.57 4.49 3.97 4.32 4.63 1.95 4.68 3.83 4.15 2.5  1.52 6.47 1.26 5.57 6.11 | 4.00
SparseNeuS ft    | 1.29 2.27 1.57 0.88 1.61 1.86 1.06 1.27 1.42 1.07 0.99 0.87 0.54 1.15 1.18 | 1.27
MVSNeRF          | 1.96 3.27 2.54 1.93 2.57 2.71 1.82 1.72 2.29 1.75 1.72 1.47 1.29 2.09 2.26 | 2.09
PixelNerf        | 5.13 8.07 5.85 4.4  7.11 4.64 5.68 6.76 9.05 6.11 3.95 5.92 6.26 6.89 6.93 | 6.28
SparseNeuS infer | 1.68 3.06 2.25 1.1  2.37 2.18 1.28 1.47 1.8  1.23 1.19 1.17 0.75 1.56 1.55 | 1.64
VolRecon         | 1.2  2.59 1.56 1.08 1.43 1.92 1.11 1.48 1.42 1.05 1.19 1.38 0.74 1.23 1.27 | 1.38
ReTR             | 1.05 2.31 1.44 0.98 1.18 1.52 0.88 1.35 1.3  0.87 1.07 0.77 0.59 1.05 1.12 | 1.17
SparseCraft      | 1.17 1.74 1.8  0.7  1.19 1.53 0.83 1.05 1.42 0.78 0.8  0.56 0.44 0.77 0.84 | 1.04
"""
DTU_RECON: tuple[ReconRow, ...] = tuple(
    ReconRow(method, chamfer, mean) for method, (chamfer, (mean,)) in _table_rows(_DTU_RECON_TABLE)
)


@dataclass(frozen=True)
class NvsRow:
    """One method of ``tab:novelview_comparison``: DTU object (masked) metrics at 3, 6 and 9 views.

    Each field holds the values at ``NVS_VIEWS`` = (3, 6, 9) input views. average: RegNeRF's geometric
    mean of (MSE, sqrt(1 - SSIM), LPIPS), as printed.
    """

    method: str
    psnr: tuple[float, float, float]
    ssim: tuple[float, float, float]
    lpips: tuple[float, float, float]
    average: tuple[float, float, float]

    def value(self, metric: str, views: int) -> float:
        """The published ``metric`` (one of ``NVS_METRICS``) at ``views`` input views."""
        return getattr(self, metric)[NVS_VIEWS.index(views)]


# tab:novelview_comparison: method | PSNR | SSIM | LPIPS | Average, each at NVS_VIEWS input views.
_DTU_NVS_TABLE = """
SRF          | 15.32 17.54 18.35 | 0.671 0.73  0.752 | 0.304 0.25  0.232 | 0.171 0.132 0.12
PixelNeRF    | 16.82 19.11 20.4  | 0.695 0.745 0.768 | 0.27  0.232 0.22  | 0.147 0.115 0.1
MVSNerf      | 18.63 20.7  22.4  | 0.769 0.823 0.853 | 0.197 0.156 0.135 | 0.113 0.088 0.068
SRF ft       | 15.68 18.87 20.75 | 0.698 0.757 0.785 | 0.281 0.225 0.205 | 0.162 0.114 0.093
PixelNeRF ft | 18.95 20.56 21.83 | 0.71  0.753 0.781 | 0.269 0.223 0.203 | 0.125 0.104 0.09
MVSNeRF ft   | 18.54 20.49 22.22 | 0.769 0.822 0.853 | 0.197 0.155 0.135 | 0.113 0.089 0.069
DietNeRF     | 11.85 20.63 23.83 | 0.633 0.778 0.823 | 0.314 0.201 0.173 | 0.243 0.101 0.068
RegNerf      | 18.89 22.2  24.93 | 0.745 0.841 0.884 | 0.19  0.117 0.089 | 0.112 0.071 0.047
FreeNerf     | 19.92 23.25 25.38 | 0.787 0.844 0.888 | 0.182 0.137 0.096 | 0.098 0.068 0.046
MixNerf      | 18.95 22.3  25.03 | 0.744 0.835 0.879 | 0.203 0.102 0.065 | 0.113 0.066 0.042
FlipNerf     | 19.55 22.45 25.12 | 0.767 0.839 0.882 | 0.18  0.098 0.062 | 0.101 0.064 0.041
DiffusioNerf | 16.2  20.34 25.18 | 0.698 0.818 0.883 | 0.207 0.139 0.095 | 0.146 0.081 0.047
SparseCraft  | 20.55 23.72 26.03 | 0.832 0.888 0.917 | 0.116 0.074 0.058 | 0.084 0.052 0.037
"""
DTU_NVS: tuple[NvsRow, ...] = tuple(NvsRow(method, *cells) for method, cells in _table_rows(_DTU_NVS_TABLE))


@dataclass(frozen=True)
class AblationColumn:
    """One column (or row) of an ablation table, mapped to the ``conf/ablation`` choice that runs it.

    label: the paper's description; ablation: our config name; chamfer in mm (DTU, one of the two 3-view
    sets); psnr / lpips: DTU 3-view novel view synthesis, None where the table does not report them.
    """

    label: str
    ablation: str
    chamfer: float
    psnr: float | None = None
    lpips: float | None = None


# tab:taylor_chamfer: Taylor losses vs their direct-supervision baselines (rows of the table).
ABLATION_TAYLOR: tuple[AblationColumn, ...] = (
    AblationColumn("SDF loss", "sdf_loss", 1.34),
    AblationColumn("L_tay(p)", "tay_p", 1.17),
    AblationColumn("L_tay(p) + Normal loss", "tay_p_normal", 1.10),
    AblationColumn("L_tay(p) + L_tay(q)", "tay_pq", 1.08),
)

# tab:prog_psnr: progressive hash encoding x all MVS losses, in the table's column order.
ABLATION_PROGRESSIVE: tuple[AblationColumn, ...] = (
    AblationColumn("neither", "no_progressive_none", 4.11, psnr=15.65),
    AblationColumn("all losses, no prog. enc.", "no_progressive", 1.16, psnr=16.14),
    AblationColumn("prog. enc., no losses", "none", 2.56, psnr=18.06),
    AblationColumn("all losses + prog. enc.", "full", 1.01, psnr=20.55),
)

# tab:ablation_chamfer: the seven combinations of L_tay(p), L_tay(q), L_col(p), in the table's order.
# The last column (no loss) is "our method without progressive encoding and MVS regularization" (the
# paper's text), and its numbers equal the first column of tab:prog_psnr: hence no_progressive_none,
# not none (which keeps the progressive encoding; 2.56 mm in tab:prog_psnr).
ABLATION_LOSSES: tuple[AblationColumn, ...] = (
    AblationColumn("L_tay(p) + L_tay(q) + L_col(p)", "full", 1.01, psnr=20.55, lpips=0.116),
    AblationColumn("L_tay(p) + L_tay(q)", "tay_pq", 1.08, psnr=19.65, lpips=0.132),
    AblationColumn("L_tay(p) + L_col(p)", "tay_p_col", 1.09, psnr=19.44, lpips=0.146),
    AblationColumn("L_tay(p)", "tay_p", 1.17, psnr=19.27, lpips=0.152),
    AblationColumn("L_tay(q)", "tay_q", 1.14, psnr=20.12, lpips=0.127),
    AblationColumn("L_col(p)", "col", 2.41, psnr=18.05, lpips=0.192),
    AblationColumn("none (baseline)", "no_progressive_none", 4.11, psnr=15.65, lpips=0.269),
)

# Report table name -> (the paper's label, its columns).
ABLATION_TABLES: dict[str, tuple[str, tuple[AblationColumn, ...]]] = {
    "ablation_losses": ("tab:ablation_chamfer", ABLATION_LOSSES),
    "ablation_progressive": ("tab:prog_psnr", ABLATION_PROGRESSIVE),
    "ablation_taylor": ("tab:taylor_chamfer", ABLATION_TAYLOR),
}


def recon_row(method: str) -> ReconRow:
    """The ``tab:reconstruction_comparison`` row of ``method`` (KeyError if the paper has none)."""
    for row in DTU_RECON:
        if row.method == method:
            return row
    raise KeyError(method)


def nvs_row(method: str) -> NvsRow:
    """The ``tab:novelview_comparison`` row of ``method`` (KeyError if the paper has none)."""
    for row in DTU_NVS:
        if row.method == method:
            return row
    raise KeyError(method)
