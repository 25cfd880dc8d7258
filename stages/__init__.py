"""The pipeline's stages, declared explicitly in run order (see pipeline/stage.py)."""
from __future__ import annotations

from stages import (cad_library, dataset, evaluate, fit_shapes, init_disparity, predict_fullframe, predict_idisp,
                    render_pseudo_gt, shape_basis, synth_data, train_fullframe, train_idisp)
from stages.common import PseudoGtParams

STAGES = (synth_data.STAGE, dataset.STAGE, cad_library.STAGE, shape_basis.STAGE, init_disparity.STAGE,
          fit_shapes.STAGE, render_pseudo_gt.STAGE, train_idisp.STAGE, predict_idisp.STAGE, train_fullframe.STAGE,
          predict_fullframe.STAGE, evaluate.STAGE)

# Profile sections: one per stage, plus [pseudo_gt] (the point source), read by fit-shapes and
# render-pseudo-gt.
SCHEMA: dict[str, type] = {st.section: st.params_cls for st in STAGES} | {"pseudo_gt": PseudoGtParams}

