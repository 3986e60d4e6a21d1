# fillsense: every target sets itself up from a fresh clone.
TORCH_SPEC ?= torch==2.13.0
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.fillsense-setup
# What the installed environment was built from; a change re-runs the install.
SETUP_KEY = $(TORCH_SPEC) $(shell cat pyproject.toml | cksum | cut -d' ' -f1)
SCALE ?= demo
# Where make demo keeps the recordings and cache, and its runs, store and report.
DATA ?= data
OUTPUTS ?= outputs
export PIP_DISABLE_PIP_VERSION_CHECK = 1

# After a sweep that failed (its status in $$failed) and its report of what finished: the
# sweep's summary again, last on the screen, and its exit status. The same command again
# reruns only the jobs that did not finish.
fail_with_summary = if [ -n "$$failed" ]; then echo ""; cat $(1)/failed_jobs.txt 2>/dev/null; \
	echo "make: the sweep failed (exit status $$failed); run the same make command again to rerun only what did not finish"; \
	exit $$failed; fi

.PHONY: setup test test-fast demo unseen tensorboard bench bench-paper lint clean clean-data clean-outputs tensorboard-nets

setup:
	@if [ -f "$(STAMP)" ] && [ "$$(cat $(STAMP))" = "$(SETUP_KEY)" ]; then \
		echo "setup: $(VENV) is up to date ($(TORCH_SPEC))"; \
	else \
		set -e; \
		[ -x "$(PY)" ] || $(PYTHON) -m venv $(VENV); \
		echo "setup: installing $(TORCH_SPEC) first, then fillsense[dev,deploy]"; \
		$(PY) -m pip install --quiet $(TORCH_SPEC); \
		$(PY) -m pip install --quiet -e '.[dev,deploy]'; \
		echo "$(SETUP_KEY)" > $(STAMP); \
	fi

test: setup
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder --durations=10

# The tests not marked slow (no training of the tiny dataset's nets): a check while editing.
test-fast: setup
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder -m "not slow"

# The main job on the embedded default: simulate the recordings (if absent), ingest, the demo
# experiment (7 strategies x 3 seeds, two jobs at a time), the report. Re-running resumes.
demo: setup
	$(PY) -m fillsense.simulate scale=$(SCALE) skip_existing=true out_dir=$(DATA)/simulated/$(SCALE) \
		'hydra.run.dir=$(OUTPUTS)/simulate/$${now:%Y-%m-%d_%H-%M-%S}'
	$(PY) -m fillsense.ingest data.dataset_dir=$(DATA)/simulated/$(SCALE) data.cache_dir=$(DATA)/cache \
		'hydra.run.dir=$(OUTPUTS)/ingest/$${now:%Y-%m-%d_%H-%M-%S}'
	$(PY) -m fillsense.train -m experiment=demo data.dataset_dir=$(DATA)/simulated/$(SCALE) \
		data.cache_dir=$(DATA)/cache store_dir=$(OUTPUTS)/store hydra.sweep.dir=$(OUTPUTS)/sweeps/demo \
		|| failed=$$?; \
	$(PY) -m fillsense.report $(OUTPUTS)/sweeps/demo || exit $$?; \
	echo ""; \
	echo "Report:      $(OUTPUTS)/sweeps/demo/report.md (figures beside it)"; \
	echo "TensorBoard: make tensorboard   (then open http://localhost:6006; the nets' own curves: make tensorboard-nets)"; \
	$(call fail_with_summary,$(OUTPUTS)/sweeps/demo)

# Containers never seen: make demo (resumed where done), then experiment=unseen (whole instances
# held out, 3 folds x 3 seeds) and one report of both sweeps: the three protocols side by side.
unseen: demo
	$(PY) -m fillsense.train -m experiment=unseen data.dataset_dir=$(DATA)/simulated/$(SCALE) \
		data.cache_dir=$(DATA)/cache store_dir=$(OUTPUTS)/store hydra.sweep.dir=$(OUTPUTS)/sweeps/unseen \
		|| failed=$$?; \
	$(PY) -m fillsense.report $(OUTPUTS)/sweeps/unseen --with $(OUTPUTS)/sweeps/demo || exit $$?; \
	echo ""; \
	echo "Report:      $(OUTPUTS)/sweeps/unseen/report.md (make demo's runs pooled in)"; \
	$(call fail_with_summary,$(OUTPUTS)/sweeps/unseen)

# The jobs of every sweep and single run; the unimodal nets' own learning curves (each net once,
# in the store, whichever job trained it) apart, in make tensorboard-nets.
tensorboard: setup
	$(VENV)/bin/tensorboard --logdir_spec sweeps:$(OUTPUTS)/sweeps,runs:$(OUTPUTS)/runs --port 6006

tensorboard-nets: setup
	$(VENV)/bin/tensorboard --logdir $(OUTPUTS)/store/logs --port 6007

# Speed against baselines measured in the same run (results in outputs/bench/). bench_demo runs
# make demo from empty folders first; the others then use its recordings (about 12 min in all).
BENCH := outputs/bench/demo/data
bench: setup
	$(PY) benchmarks/bench_demo.py --work outputs/bench/demo
	$(PY) benchmarks/bench_ingest.py --dataset $(BENCH)/simulated/demo
	$(PY) benchmarks/bench_train.py --dataset $(BENCH)/simulated/demo --cache $(BENCH)/cache
	$(PY) benchmarks/bench_sweep.py --dataset $(BENCH)/simulated/demo --cache $(BENCH)/cache
	$(PY) benchmarks/bench_recipe.py --dataset $(BENCH)/simulated/demo --cache $(BENCH)/cache
	$(PY) benchmarks/bench_export.py --sweep outputs/bench/demo/outputs/sweeps/demo
	$(PY) benchmarks/bench_stream.py --dataset $(BENCH)/simulated/demo --work outputs/bench/stream

# The paper's experiment at the paper's size (scale=paper: ~35 GiB of recordings, simulated once
# into data/simulated/paper): stage times, the CNN's images/s against a bare loop, GPU use. Made
# for a GPU; without one it runs at 1 seed, 64 px and says so. BENCH_PAPER_ARGS: its options.
bench-paper: setup
	$(PY) benchmarks/bench_paper.py --dataset $(DATA)/simulated/paper --work $(OUTPUTS)/bench/paper \
		$(BENCH_PAPER_ARGS)

lint: setup
	$(VENV)/bin/ruff check src tests
	$(VENV)/bin/ruff format --check src tests

# What make demo writes: data/ (recordings and cache) and outputs/ (runs, store, reports).
clean: clean-data clean-outputs

clean-data:
	rm -rf $(DATA)/simulated $(DATA)/cache

clean-outputs:
	find $(OUTPUTS) -mindepth 1 -maxdepth 1 ! -name .gitkeep -exec rm -rf {} +
