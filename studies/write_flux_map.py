"""Write the shipped example flux map, the BMW i3 fit tabulated on a grid.

    python studies/write_flux_map.py [OUT.csv]

(default: ``src/pmsg_nmpc/sim/scenarios/maps/bmw_i3_fit.csv``). The map is generated
from the algebraic saturation model's shipped parameters (``plant.saturation``), not
from a finite-element analysis: it is an example of the layout and a check of the map
plant against the model it was tabulated from (docs/saturation.md).
"""

from __future__ import annotations

import sys
from pathlib import Path

from pmsg_nmpc.plant.flux_map import bmw_i3_fit_map, write_flux_map_csv

COMMENT = """BMW i3 flux map generated from the shipped algebraic saturation fit
(pmsg_nmpc.plant.saturation.SaturationParams(), docs/saturation.md), not from FEM.
Rotor frame, motor convention, peak amplitude-invariant dq; every 25 A.
Written by studies/write_flux_map.py."""
DEFAULT = Path(__file__).parent.parent / "src/pmsg_nmpc/sim/scenarios/maps/bmw_i3_fit.csv"

if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT
    write_flux_map_csv(out, bmw_i3_fit_map(), COMMENT)
    print(f"wrote {out}")
