# Thin calls of the dlpose CLI. On a fresh clone `make test` and `make demo` are one command each:
# both build the virtual environment first when it is missing or older than pyproject.toml.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DLPOSE := $(BIN)/dlpose
JOBS ?= 2
# This workplace's pip config names local package folders that may be absent; pip warns about
# each one on every lookup. The filter keeps those lines out of the log and nothing else.
PIP_NOISE := is ignored: it is neither a file nor a directory

.PHONY: install test demo check-demo quality refine reproduce bench lint format clean gpu-check app

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[dev]' 2> >(grep -v "$(PIP_NOISE)" >&2)
	touch $(STAMP)

# pytest exits 5 when it collects no test: make treats that as a failure, as CI must.
# Two pytest workers (pytest-xdist), a file's tests on one worker (its module fixtures made
# once): the stage tests run one torch thread each, so two cores take two of them at a time;
# TEST_WORKERS=0 runs them in this process. --no-loadscope-reorder keeps the files in the order
# tests/conftest.py puts them (the end-to-end file, half the suite's time, first): xdist's own
# order, by number of tests, sent that file of 11 tests last, and one worker ran it alone for
# the last ~3 minutes. Quiet, this 2-core machine: 7:52 and 8:35 before, 8:16 with it (the
# end-to-end tests then run beside the others, and slower): the same within the suite's swing.
TEST_WORKERS ?= 2
test: install
	$(BIN)/python -m pytest $(if $(filter-out 0,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder)

# The demo (stages/scoring/demo.py): the refinement rounds first (the simulated annotator annotates
# each round through the same files and import a person's go through), then the rest of the
# DAG, then the headline figures; its wall time is the figure demo.wall_s. `make check-demo`
# holds the figures to the issues' bars (stages/registry.py CHECKS), as CI does.
# The 40 real DLPose frames with the authors' keypoints (shared/reference/README.md), where
# this checkout has them: stage score-real runs the demo's models on them (real.* figures).
REAL_FRAMES ?= $(wildcard ../shared/reference)
demo: install
	$(DLPOSE) demo --preset demo --workdir work/demo --jobs $(JOBS) $(if $(REAL_FRAMES),--set inputs.real_frames=$(REAL_FRAMES))

check-demo: install
	$(DLPOSE) metrics --preset demo --workdir work/demo --check

# The demo's data and a Path2Pose close to the paper's size, trained for under an hour on a
# 2-core CPU (issue 15's figures); niced, as the machine may be shared.
QUALITY = --preset demo --config stages/presets/quality.yaml --workdir work/quality
quality: install
	nice -n 19 $(DLPOSE) refine --annotator simulated $(QUALITY) --jobs $(JOBS)
	nice -n 19 $(DLPOSE) run $(QUALITY) --jobs $(JOBS)
	$(DLPOSE) metrics $(QUALITY)

# A lab's videos, in rounds: `make refine VIDEOS=/data/videos` exports a round to annotate in
# labelme and stops; annotate it, run `make refine VIDEOS=...` again (it imports the round,
# retrains, re-estimates and exports the next); `make reproduce VIDEOS=...` builds the dataset
# and trains Path2Pose. PRESET=demo runs the demo's small models on them (a CPU); CONFIG=FILE
# adds a YAML file of your settings over the preset (a frame rate per file, say); lab.yaml first
# takes away the names of the demo's own test larva.
# The work folder keeps the preset and config it was first run with: RECONFIGURE=1 makes
# the ones of this call its own (a CONFIG added or edited later).
WORK ?= work/lab
PRESET ?= paper
LAB_INPUTS = --set inputs.videos=$(VIDEOS) $(if $(ANNOTATIONS),--set inputs.annotations=$(ANNOTATIONS)) $(LAB_CONFIG) $(if $(RECONFIGURE),--reconfigure)
LAB_CONFIG = --config stages/presets/lab.yaml $(if $(CONFIG),--config $(CONFIG))
refine reproduce: install
	@if [ -z "$(VIDEOS)" ]; then echo "make $@ needs VIDEOS=DIR, a folder of your videos (make demo runs on synthetic ones)" >&2; exit 2; fi
	@if [ ! -d "$(VIDEOS)" ]; then echo "VIDEOS=$(VIDEOS): no such folder" >&2; exit 2; fi
	$(DLPOSE) $(if $(filter refine,$@),refine,run) --preset $(PRESET) --workdir $(WORK) --jobs $(JOBS) $(LAB_INPUTS)
	$(if $(filter reproduce,$@),$(DLPOSE) metrics --preset $(PRESET) --workdir $(WORK) $(LAB_CONFIG))

# P2P_PUBLIC=DIR (a clone of github.com/chenjj0702/Path2Pose) adds the ratios to the public code.
bench: install
	$(DLPOSE) bench --workdir work

# The page to draw paths on and watch the demo's larva crawl them (`make demo` first);
# http://127.0.0.1:8000/, Ctrl-C stops it. CHECKPOINT=DIR/checkpoint.pt serves another model.
CHECKPOINT ?= work/demo/path2pose/checkpoint.pt
app: install
	$(DLPOSE) app --checkpoint $(CHECKPOINT)

# On a machine with a CUDA GPU: one epoch of Path2Pose at the paper's settings with AMP,
# checked (autocast, finite losses, AMP ~ float32, resume) and timed; exit code 0 = passed.
gpu-check: install
	$(DLPOSE) gpu-check --out work/gpu-check $(if $(wildcard work/demo/dataset/train.npy),--dataset work/demo/dataset)

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

# work/ goes, except the annotation rounds a person saved files in (dlpose clean keeps them).
clean:
	if [ -x $(DLPOSE) ] && [ -d work ]; then $(DLPOSE) clean work; else rm -rf work; fi
	rm -rf .pytest_cache .ruff_cache build *.egg-info
	find . -name __pycache__ -type d -prune -not -path './.venv/*' -exec rm -rf {} +

# Issue 19, measured: pose NMPJPE and the segmenter's mask IoU against annotated frames, with
# and without pretraining on simulated larvae (stages/presets/pretrain.yaml), on a finished
# demo's frames, crops and truth (DEMO=work/demo: `make demo` first; they are read, not
# changed), in work/pretrain. About 75 minutes of one core; niced, one torch thread, as the
# machine may be shared.
DEMO ?= work/demo
PRETRAIN = --preset demo --config stages/presets/pretrain.yaml --workdir work/pretrain \
	$(foreach a,frames clips crops truth,--set inputs.$(a)=$(abspath $(DEMO))/$(a))
.PHONY: pretrain-curve
pretrain-curve: install
	@if [ ! -d "$(DEMO)/crops" ]; then echo "DEMO=$(DEMO): no finished demo there (make demo first)" >&2; exit 2; fi
	DLPOSE_TORCH_THREADS=1 nice -n 19 $(DLPOSE) run pretrain-curve pretrain-segmenter-curve $(PRETRAIN)
	$(DLPOSE) metrics $(PRETRAIN)
	@echo "curves: work/pretrain/pretrain_curve/curve.md, curve.png, pretrain_segmenter_curve/curve.md"

# Issue 32, measured: the refinement queue's frames against as many chosen at random, evenly in
# time and by DeepLabCut's k-means, over 5 seeds, each retraining round 1 from round 0's model,
# on a finished demo's folders (DEMO=work/demo, read, not changed), in work/frame-choice
# (stages/presets/frame_choice.yaml; 35-45 minutes on 2 cores at batches of 32, less at the
# demo's 16; niced, as the machine may be shared).
FRAME_CHOICE = --preset demo --config stages/presets/frame_choice.yaml --workdir work/frame-choice \
	$(foreach a,labels keypoint_model frames clips crops truth,--set inputs.$(a)=$(abspath $(DEMO))/$(a))
.PHONY: frame-choice
frame-choice: install
	@if [ ! -d "$(DEMO)/crops" ]; then echo "DEMO=$(DEMO): no finished demo there (make demo first)" >&2; exit 2; fi
	nice -n 19 $(DLPOSE) run refine-baseline $(FRAME_CHOICE)
	$(DLPOSE) metrics $(FRAME_CHOICE)
	@cat work/frame-choice/refine_baseline/frame_choice.md
