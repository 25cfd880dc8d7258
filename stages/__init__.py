"""The pipeline's stages, declared explicitly in run order (see pipeline/stage.py)."""
from __future__ import annotations

import click

from stages import cad_library, dataset, shape_basis, synth_data

STAGES = (synth_data.STAGE, dataset.STAGE, cad_library.STAGE, shape_basis.STAGE)

# Profile sections: one per stage (sections shared by several stages would be added here).
SCHEMA: dict[str, type] = {st.section: st.params_cls for st in STAGES}


def standalone_commands() -> dict[str, click.Command]:
    """Stages whose CLI has options beyond the common ones."""
    return {"synth-data": synth_data.standalone_command()}
