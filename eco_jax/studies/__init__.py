"""Studies: each one compiled call over (weights or variants) x plans x samples.

``paper``: the ECO paper's studies (weight sweep, multi-sample deficit, boundary ablation, operator
ladder, deficit law). Figures are drawn from these results by ``eco_jax.plotting``.
"""

from .paper import LAW_PROFILES as LAW_PROFILES
from .paper import OPERATOR_NAMES as OPERATOR_NAMES
from .paper import PAPER_ORDER as PAPER_ORDER
from .paper import PAPER_WEIGHTS as PAPER_WEIGHTS
from .paper import StudyConfig as StudyConfig
from .paper import StudyInputs as StudyInputs
from .paper import StudyResult as StudyResult
from .paper import boundary_ablation as boundary_ablation
from .paper import default_grid as default_grid
from .paper import deficit_law as deficit_law
from .paper import format_table as format_table
from .paper import multi_sample as multi_sample
from .paper import operator_ladder as operator_ladder
from .paper import product_grid as product_grid
from .paper import study_inputs as study_inputs
from .paper import weight_sweep as weight_sweep

__all__ = [
    "LAW_PROFILES",
    "OPERATOR_NAMES",
    "PAPER_ORDER",
    "PAPER_WEIGHTS",
    "StudyConfig",
    "StudyInputs",
    "StudyResult",
    "boundary_ablation",
    "default_grid",
    "deficit_law",
    "format_table",
    "multi_sample",
    "operator_ladder",
    "product_grid",
    "study_inputs",
    "weight_sweep",
]
