# One-command set-up: every target creates .venv and installs what it needs on first use.
PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
VALIDATOR := tools/gltf-validator/node_modules/gltf-validator/package.json
WEB := service/static/vendor/three/VERSION
DEMO_OUT ?= out/demo

.PHONY: demo test test-all lint bench train train-gpu validator web openapi bad-files clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[service,dev,wan]'
	touch $(STAMP)

$(VALIDATOR): tools/gltf-validator/package-lock.json
	cd tools/gltf-validator && npm ci --no-audit --no-fund --silent
	touch $(VALIDATOR)

validator: $(VALIDATOR)

## web: three.js for the page at / (vendored into service/static/vendor) and playwright-core for its tests
$(WEB): web/package-lock.json web/install.mjs
	cd web && npm ci --no-audit --no-fund --silent && node install.mjs

web: $(WEB)

## demo: the main job on the bundled example (CPU, no server)
demo: $(STAMP)
	$(BIN)/rdmesh inspect examples/robot_dance/mesh.glb
	$(BIN)/rdmesh animate examples/robot_dance/mesh.glb examples/robot_dance/video_bg.mp4 -o $(DEMO_OUT)/robot.glb
	@echo "outputs: $(DEMO_OUT)/robot.glb (animated glTF), $(DEMO_OUT)/robot_preview.mp4, $(DEMO_OUT)/robot_report.json"

## test: lint + the default test suite (what CI runs)
test: $(STAMP) $(VALIDATOR) $(WEB)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -m "not slow" -q

test-all: $(STAMP) $(VALIDATOR) $(WEB)
	$(BIN)/python -m pytest -q

# The code's layout is by hand (line length 120, checked by `ruff check`); `ruff format` has never been applied
# and would rewrap 108 files, so its check is not part of lint.
lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python bench/bench_silhouette.py
	$(BIN)/python bench/bench_model.py
	$(BIN)/python bench/bench_pipeline.py

## train: reproduce model/weights/small.safetensors from scratch on the CPU (resumable)
train: $(STAMP)
	tools/train_small.sh

## train-gpu: train the base preset on one CUDA GPU in one run (~9 min; tools/train_gpu.sh, .whl from tools/gpu_wheels.sh)
train-gpu:
	tools/train_gpu.sh

openapi: $(STAMP)
	$(BIN)/python -m service.openapi > openapi.yaml

bad-files: $(STAMP)
	$(BIN)/python tests/data/make_bad_meshes.py

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache tools/gltf-validator/node_modules web/node_modules service/static/vendor
