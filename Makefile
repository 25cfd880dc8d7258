# Disp R-CNN pipeline. The DAG itself is declared once, in stages/ (see `disprcnn dag`): each stage
# target runs that stage, and the runner first runs whatever upstream of it is missing, reusing
# every complete version. So `make dataset` after `make data` costs seconds.
#
#   make all                         every stage on the demo profile (the README's first command)
#   make test                        the test suite (the README's second command)
#   make synth-data PROFILE=tiny SET='synth_data.seed=7 synth_data.n_train=10'
#   make bench                       benchmarks, results in artifacts/bench/

PROFILE ?= demo
SET ?=
WORKERS ?= 2
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DISPRCNN := $(VENV)/bin/disprcnn
STAMP := $(VENV)/.installed
STAGE_ARGS = --profile $(PROFILE) $(foreach s,$(SET),--set '$(s)') --workers $(WORKERS)

.PHONY: all test bench venv data synth-data dataset cad-library shape-basis shape-prior dag artifacts clean-artifacts

# Every sink of the DAG (the runner builds what each needs).
all: dataset shape-basis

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

cad-library: $(STAMP)
	$(DISPRCNN) cad-library $(STAGE_ARGS)

shape-basis: $(STAMP)
	$(DISPRCNN) shape-basis $(STAGE_ARGS)

shape-prior: shape-basis

dag: $(STAMP)
	$(DISPRCNN) dag --profile $(PROFILE) $(foreach s,$(SET),--set '$(s)')

artifacts: $(STAMP)
	$(DISPRCNN) artifacts

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(DISPRCNN) bench synth-sgbm --profile $(PROFILE) $(foreach s,$(SET),--set '$(s)')
	$(DISPRCNN) bench synth-speed --profile $(PROFILE) $(foreach s,$(SET),--set '$(s)')
	$(DISPRCNN) bench tsdf --profile $(PROFILE) $(foreach s,$(SET),--set '$(s)')
	$(DISPRCNN) bench field-sampling --profile $(PROFILE) $(foreach s,$(SET),--set '$(s)')

clean-artifacts:
	rm -rf artifacts/*/ artifacts/bench
