"""Built-in networks (``voltsense.networks.desl_microgrid()`` and friends)."""

from voltsense.grid.library import (
    cigre_lv_residential,
    cigre_lv_residential_pandapower,
    desl_microgrid,
    desl_pandapower,
)

__all__ = [
    "cigre_lv_residential",
    "cigre_lv_residential_pandapower",
    "desl_microgrid",
    "desl_pandapower",
]
