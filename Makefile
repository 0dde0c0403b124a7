# Set-up and main entry points. `make demo` and `make test` create .venv and install everything on first use;
# afterwards they cost seconds (each install step is guarded by a stamp file).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_VERSION := 2.13.0
STAMP := $(VENV)/.roboflow4d-installed
LIBERO_STAMP := $(VENV)/.roboflow4d-libero

.PHONY: setup setup-libero demo test test-fast lint bench recipe-push recipe-stack recipe-pick reproduce-maniskill \
	clean-venv

setup: $(STAMP) $(VENV)/lavapipe/.checked

# LIBERO is an extra (622 MB, two minutes): `make test` installs it, `make demo` does not need it.
setup-libero: setup $(LIBERO_STAMP)

$(LIBERO_STAMP): $(STAMP)
	$(BIN)/pip install -q -e '.[maniskill,lerobot,libero,dev]'
	touch $@

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# torch first: keep an installed one, otherwise the pinned CPU-friendly release (anything else may pull a
# multi-GB CUDA build). Then the project with the simulator and LeRobot extras.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install -q torch==$(TORCH_VERSION)
	$(BIN)/pip install -q -e '.[maniskill,lerobot,dev]'
	touch $@

# A CPU Vulkan driver for SAPIEN where no GPU driver exists (found at run time by roboflow4d.rendering).
$(VENV)/lavapipe/.checked: scripts/setup_vulkan.sh | $(BIN)/python
	bash scripts/setup_vulkan.sh $(VENV)/lavapipe
	mkdir -p $(VENV)/lavapipe && touch $@

demo: setup
	$(BIN)/roboflow4d demo --out outputs/demo

test: setup-libero
	$(BIN)/ruff check src tests benchmarks scripts
	$(BIN)/python -m pytest -q

# everything but the simulator tests (marked `sim`): a couple of minutes
test-fast: setup
	$(BIN)/ruff check src tests benchmarks scripts
	$(BIN)/python -m pytest -q -m "not sim"

lint: setup
	$(BIN)/ruff check src tests benchmarks scripts

# Every speed table of docs/results/speed.md in one run, on the shipped PushCube pair; the compiled path's
# accuracy is measured on the held-out samples of six fresh PushCube demos (seeds 40000.., used nowhere
# else), made first if missing, as the world model's recipe (`push`) makes its flows.
BENCH_FLOWS = outputs/bench/push_recipe_flows.h5
bench: setup
	test -f $(BENCH_FLOWS) || { $(BIN)/roboflow4d collect --env PushCube-v1 --num-demos 6 --seed 40000 \
		--out outputs/bench/push_demos && $(BIN)/roboflow4d make-flows --demos outputs/bench/push_demos \
		--out $(BENCH_FLOWS) --val-fraction 0.5; }
	$(BIN)/python benchmarks/plan_latency.py --model checkpoints/pushcube-push --flows $(BENCH_FLOWS) \
		--out outputs/bench/plan_latency.json

# The named recipes of docs/recipes.md, from demos to their records in docs/results/recipes/; re-run to continue.
recipe-push: setup
	BIN=$(BIN) bash scripts/recipe.sh push

recipe-stack: setup
	BIN=$(BIN) bash scripts/recipe.sh stack-goal

recipe-pick: setup
	BIN=$(BIN) bash scripts/recipe.sh pick-goal

# The paper's ManiSkill3 table, stage by stage: re-run to continue; finished stages are recorded (small JSON)
# in docs/results/maniskill/ and skipped, on this machine or another. ARGS passes options, e.g.
# make reproduce-maniskill ARGS="--tasks PushCube-v1"; ARGS=--sealed adds the sealed table (once, after every choice)
reproduce-maniskill: setup
	$(BIN)/roboflow4d reproduce --work runs/reproduce --results docs/results/maniskill $(ARGS)

clean-venv:
	rm -rf $(VENV)
