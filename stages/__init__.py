"""The pipeline's stages, declared explicitly in run order (see pipeline/stage.py).

Importing the registry imports every stage module, so none of them imports torch at module level:
the network configurations come from ``networks.configs`` and each stage imports torch and the
network modules in the functions that compute with them."""
from __future__ import annotations

from networks.configs import Box3DConfig, IDispNetConfig, StereoMaskRCNNConfig
from readers.sections import ChunkSizes, DetectedRoIParams, PseudoGtParams, TrainingParams
from stages import (
                    cad_library,
                    check_pseudo_gt,
                    dataset,
                    evaluate,
                    evaluate_2d,
                    fit_shapes,
                    init_disparity,
                    mask_clouds,
                    predict_2d,
                    predict_box3d,
                    predict_fullframe,
                    predict_idisp,
                    render_pseudo_gt,
                    shape_basis,
                    synth_data,
                    train_box3d,
                    train_fullframe,
                    train_idisp,
                    train_smrcnn,
)

# The -vob family (fit-shapes-vob to predict-box3d-vob) is Table 1's Ours (vob) row beside a pob
# profile; evaluate builds it only with evaluate.vob_row = true.
STAGES = (synth_data.STAGE, dataset.STAGE, cad_library.STAGE, shape_basis.STAGE, init_disparity.STAGE,
          fit_shapes.STAGE, render_pseudo_gt.STAGE, check_pseudo_gt.STAGE, train_smrcnn.STAGE, predict_2d.STAGE, evaluate_2d.STAGE,
          train_idisp.STAGE, predict_idisp.STAGE, predict_idisp.DETECTED_STAGE, train_fullframe.STAGE,
          predict_fullframe.STAGE, mask_clouds.SGBM_STAGE, mask_clouds.FULLFRAME_STAGE, mask_clouds.EXACT_STAGE,
          train_box3d.STAGE, train_box3d.DETECTED_STAGE, train_box3d.SGBM_STAGE, train_box3d.EXACT_STAGE,
          fit_shapes.VOB_STAGE, render_pseudo_gt.VOB_STAGE, train_idisp.VOB_STAGE, predict_idisp.DETECTED_VOB_STAGE,
          train_box3d.VOB_STAGE, *predict_box3d.STAGES, evaluate.STAGE)

# Profile sections: one per stage (stages of one family share theirs: predict-idisp and
# predict-idisp-detected, clouds-*, train-box3d*, predict-box3d*), plus those several stages read:
# [pseudo_gt] (the point source, for fit-shapes and render-pseudo-gt), [smrcnn] (the stereo
# detector's architecture, for train-smrcnn), [idispnet] (iDispNet's, for both disparity trainings),
# [box3d] (the 3D detector's, for train-box3d*), [detected_rois] (which detections every
# detected-RoI cloud stage lifts, and how the detector's trainings on them find targets), [training]
# (the optimiser and its schedule, for every training); and [chunk_size], how per-item work is split.
SCHEMA: dict[str, type] = {st.section: st.params_cls for st in STAGES} | {
    "detected_rois": DetectedRoIParams,
    "pseudo_gt": PseudoGtParams, "smrcnn": StereoMaskRCNNConfig, "idispnet": IDispNetConfig, "box3d": Box3DConfig,
    "training": TrainingParams, "chunk_size": ChunkSizes}

