"""Plotting: figures drawn from study results (computing stays in ``eco_jax.studies``).

``panels``: one kind of panel on a matplotlib ``Axes`` from plain arrays, and the colours;
``layouts``: one ``Figure`` per study result; ``envelope``: the validity envelope's heat maps.
Needs matplotlib (the ``notebooks`` extra).
"""

try:
    import matplotlib as _matplotlib  # noqa: F401
except ImportError as e:  # one clear line instead of a bare ModuleNotFoundError
    raise ImportError(
        f"eco_jax.plotting needs matplotlib: pip install 'eco-jax[notebooks]' ({e})"
    ) from e

from .envelope import envelope_figure as envelope_figure
from .envelope import plot_envelope_panel as plot_envelope_panel
from .layouts import birdseye_figure as birdseye_figure
from .layouts import horizon_figure as horizon_figure
from .layouts import law_figure as law_figure
from .layouts import quickstart_figure as quickstart_figure
from .layouts import scores_figure as scores_figure
from .layouts import study_figure as study_figure
from .layouts import sweep_figure as sweep_figure
from .panels import ECO as ECO
from .panels import HISTORY as HISTORY
from .panels import MEAN as MEAN
from .panels import OTHER as OTHER
from .panels import RAW as RAW
from .panels import TRUTH as TRUTH
from .panels import VIOLATION as VIOLATION
from .panels import plot_bars as plot_bars
from .panels import plot_birdseye as plot_birdseye
from .panels import plot_heatmap as plot_heatmap
from .panels import plot_law as plot_law
from .panels import plot_paired_bars as plot_paired_bars
from .panels import plot_plan as plot_plan
from .panels import plot_rates as plot_rates

__all__ = [
    "ECO",
    "HISTORY",
    "MEAN",
    "OTHER",
    "RAW",
    "TRUTH",
    "VIOLATION",
    "birdseye_figure",
    "envelope_figure",
    "horizon_figure",
    "law_figure",
    "plot_bars",
    "plot_birdseye",
    "plot_envelope_panel",
    "plot_heatmap",
    "plot_law",
    "plot_paired_bars",
    "plot_plan",
    "plot_rates",
    "quickstart_figure",
    "scores_figure",
    "study_figure",
    "sweep_figure",
]
