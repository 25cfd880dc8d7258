# Disp R-CNN pipeline. The DAG itself is declared once, in stages/ (see `disprcnn dag`): each stage
# target runs that stage, and the runner first runs whatever upstream of it is missing, reusing
# every complete version. So `make dataset` after `make data` costs seconds.
#
#   make all                         every stage on the demo profile (the README's first command)
#   make test                        the test suite (the README's second command)
#   make synth-data PROFILE=tiny SET='synth_data.seed=7 synth_data.n_train=10'
#   make bench                       benchmarks, results in artifacts/bench/
#   make report                      the profile's measured results -> docs/results.md
#   make report SET=evaluate.vob_row=true   the same with Table 1's vob row (how docs/results.md is made)

PROFILE ?= demo
SET ?=
WORKERS ?= 2
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DISPRCNN := $(VENV)/bin/disprcnn
STAMP := $(VENV)/.installed
# VARIANT=vob|pob is a shorthand for SET='pseudo_gt.variant=...' (make pseudo-gt VARIANT=vob).
VARIANT ?=
# NPROC=N trains both networks with N processes under torchrun (make train-idisp NPROC=2), each with
# an equal share of the machine's cores as its torch threads.
NPROC ?=
THREADS_PER_PROC = $(shell n=$$(nproc); t=$$((n / $(NPROC))); [ $$t -ge 1 ] && echo $$t || echo 1)
PROFILE_ARGS = --profile $(PROFILE) $(foreach s,$(SET),--set '$(s)')$(if $(VARIANT), --set 'pseudo_gt.variant=$(VARIANT)')$(if \
	$(NPROC), --set 'training.nproc=$(NPROC)' --set 'training.threads=$(THREADS_PER_PROC)')
STAGE_ARGS = $(PROFILE_ARGS) --workers $(WORKERS)

.PHONY: all test bench venv data synth-data dataset init-disparity cad-library shape-basis shape-prior \
	fit-shapes render-pseudo-gt check-pseudo-gt pseudo-gt train-smrcnn predict-2d evaluate-2d train-idisp predict-idisp train-box3d \
	predict-idisp-detected clouds-sgbm clouds-fullframe clouds-exact train-box3d-detected predict-box3d-detected train-box3d-sgbm \
	predict-box3d-sgbm predict-box3d-fullframe train-box3d-exact predict-box3d-exact \
	predict-box3d detect train-fullframe predict-fullframe evaluate \
	vob-row fit-shapes-vob render-pseudo-gt-vob train-idisp-vob predict-idisp-detected-vob train-box3d-vob \
	predict-box3d-vob dag artifacts report clean-artifacts

# Every sink of the DAG (the runner builds what each needs).
all: evaluate evaluate-2d check-pseudo-gt

# The virtual environment: torch pinned to the builds this machine ships; pyproject keeps loose
# ranges so GPU machines keep their own.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.14.1 torchvision==0.29.1
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

data: synth-data

synth-data: $(STAMP)
	$(DISPRCNN) synth-data $(STAGE_ARGS)

dataset: $(STAMP)
	$(DISPRCNN) dataset $(STAGE_ARGS)

init-disparity: $(STAMP)
	$(DISPRCNN) init-disparity $(STAGE_ARGS)

cad-library: $(STAMP)
	$(DISPRCNN) cad-library $(STAGE_ARGS)

shape-basis: $(STAMP)
	$(DISPRCNN) shape-basis $(STAGE_ARGS)

shape-prior: shape-basis

fit-shapes: $(STAMP)
	$(DISPRCNN) fit-shapes $(STAGE_ARGS)

render-pseudo-gt: $(STAMP)
	$(DISPRCNN) render-pseudo-gt $(STAGE_ARGS)

# The pseudo-GT's depth against LiDAR, where the root has scans (its quality on real data).
check-pseudo-gt: $(STAMP)
	$(DISPRCNN) check-pseudo-gt $(STAGE_ARGS)

# The product's headline: data -> cad-library -> shape-basis -> (init-disparity) -> fit-shapes ->
# render-pseudo-gt, LiDAR-free by default (VARIANT=vob fits to LiDAR instead), and its LiDAR check.
pseudo-gt: render-pseudo-gt check-pseudo-gt

# The stereo Mask R-CNN, from scratch, on label_2 left boxes and the pseudo-GT's right boxes and masks
# (NPROC=2 trains under torchrun); a killed run resumes from its newest checkpoint.
train-smrcnn: $(STAMP)
	$(DISPRCNN) train-smrcnn $(STAGE_ARGS)

# Its detections (image_2 and image_3 only) on val and train, and their scores on val.
predict-2d: $(STAMP)
	$(DISPRCNN) predict-2d $(STAGE_ARGS)

evaluate-2d: $(STAMP)
	$(DISPRCNN) evaluate-2d $(STAGE_ARGS)

# iDispNet on the pseudo-GT (NPROC=2 trains under torchrun with DistributedDataParallel); a killed
# run resumes from its newest checkpoint.
train-idisp: $(STAMP)
	$(DISPRCNN) train-idisp $(STAGE_ARGS)

predict-idisp: $(STAMP)
	$(DISPRCNN) predict-idisp $(STAGE_ARGS)

# iDispNet on predict-2d's detected RoIs and masks, and the baselines' clouds in the same masks
# (SGBM; the full-frame network, on the frames predict-fullframe covers; the exact disparity, an
# oracle for scoring).
predict-idisp-detected: $(STAMP)
	$(DISPRCNN) predict-idisp-detected $(STAGE_ARGS)

clouds-sgbm: $(STAMP)
	$(DISPRCNN) clouds-sgbm $(STAGE_ARGS)

clouds-fullframe: $(STAMP)
	$(DISPRCNN) clouds-fullframe $(STAGE_ARGS)

clouds-exact: $(STAMP)
	$(DISPRCNN) clouds-exact $(STAGE_ARGS)

# The 3D detector on instance clouds and its KITTI label files: train-box3d / predict-box3d on the
# oracle RoIs' clouds, and one detector per method on the detected RoIs' clouds (-detected: ours,
# -sgbm, -exact; -fullframe borrows -sgbm's detector). `make detect` is the whole chain from stereo images to our 3D boxes.
train-box3d: $(STAMP)
	$(DISPRCNN) train-box3d $(STAGE_ARGS)

predict-box3d: $(STAMP)
	$(DISPRCNN) predict-box3d $(STAGE_ARGS)

train-box3d-detected: $(STAMP)
	$(DISPRCNN) train-box3d-detected $(STAGE_ARGS)

predict-box3d-detected: $(STAMP)
	$(DISPRCNN) predict-box3d-detected $(STAGE_ARGS)

train-box3d-sgbm: $(STAMP)
	$(DISPRCNN) train-box3d-sgbm $(STAGE_ARGS)

predict-box3d-sgbm: $(STAMP)
	$(DISPRCNN) predict-box3d-sgbm $(STAGE_ARGS)

predict-box3d-fullframe: $(STAMP)
	$(DISPRCNN) predict-box3d-fullframe $(STAGE_ARGS)

train-box3d-exact: $(STAMP)
	$(DISPRCNN) train-box3d-exact $(STAGE_ARGS)

predict-box3d-exact: $(STAMP)
	$(DISPRCNN) predict-box3d-exact $(STAGE_ARGS)

detect: predict-box3d-detected

# The full-frame baseline of Table 2 (same architecture, LiDAR targets).
train-fullframe: $(STAMP)
	$(DISPRCNN) train-fullframe $(STAGE_ARGS)

predict-fullframe: $(STAMP)
	$(DISPRCNN) predict-fullframe $(STAGE_ARGS)

evaluate: $(STAMP)
	$(DISPRCNN) evaluate $(STAGE_ARGS)

# Table 1's Ours (vob) row beside the pob profile: the -vob family (LiDAR fits -> their pseudo-GT ->
# an iDispNet -> its clouds of the detected RoIs -> a 3D detector), about 20 minutes on 2 cores past
# make all, then the evaluation with the row and its claim. Each -vob stage is a target too.
fit-shapes-vob: $(STAMP)
	$(DISPRCNN) fit-shapes-vob $(STAGE_ARGS)

render-pseudo-gt-vob: $(STAMP)
	$(DISPRCNN) render-pseudo-gt-vob $(STAGE_ARGS)

train-idisp-vob: $(STAMP)
	$(DISPRCNN) train-idisp-vob $(STAGE_ARGS)

predict-idisp-detected-vob: $(STAMP)
	$(DISPRCNN) predict-idisp-detected-vob $(STAGE_ARGS)

train-box3d-vob: $(STAMP)
	$(DISPRCNN) train-box3d-vob $(STAGE_ARGS)

predict-box3d-vob: $(STAMP)
	$(DISPRCNN) predict-box3d-vob $(STAGE_ARGS)

vob-row: $(STAMP)
	$(DISPRCNN) evaluate $(STAGE_ARGS) --set 'evaluate.vob_row=true'

dag: $(STAMP)
	$(DISPRCNN) dag $(PROFILE_ARGS)

artifacts: $(STAMP)
	$(DISPRCNN) artifacts

# The measured results of the profile, from the manifests (and make bench's results): docs/results.md.
report: $(STAMP)
	$(DISPRCNN) report $(PROFILE_ARGS)

test: $(STAMP)
	$(PY) -m pytest -q --durations=15

bench: $(STAMP)
	$(DISPRCNN) bench synth-sgbm $(PROFILE_ARGS)
	$(DISPRCNN) bench synth-speed $(PROFILE_ARGS)
	$(DISPRCNN) bench tsdf $(PROFILE_ARGS)
	$(DISPRCNN) bench field-sampling $(PROFILE_ARGS)
	$(DISPRCNN) bench shape-solver $(PROFILE_ARGS)
	$(DISPRCNN) bench pseudo-gt-throughput $(PROFILE_ARGS)
	$(DISPRCNN) bench real-pseudo-gt $(PROFILE_ARGS)
	$(DISPRCNN) bench occlusion-rules $(PROFILE_ARGS)
	$(DISPRCNN) bench kitti-eval $(PROFILE_ARGS)
	$(DISPRCNN) bench idisp-runtime $(PROFILE_ARGS)
	$(DISPRCNN) bench idisp-step $(PROFILE_ARGS)
	$(DISPRCNN) bench smrcnn-speed $(PROFILE_ARGS)
	$(DISPRCNN) bench infer-runtime $(PROFILE_ARGS)
	$(DISPRCNN) bench training-contention $(PROFILE_ARGS)

clean-artifacts:
	rm -rf artifacts/*/ artifacts/bench
