# GlossScan: `make run` sets up and runs the main job, `make test` sets up and runs the tests.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup system-deps run test bench-diligent bench-peer bench-speed simulate validate corpus extension fit-principled docs-figures clean

setup: system-deps $(STAMP)

# Khronos' glTF-Validator for tests/addon/test_gltf.py: the npm package, pinned, in build/node
# (git-ignored); Node.js and npm from apt only when missing. Idempotent and quiet.
GLTF_VALIDATOR_VERSION := 2.0.0-dev.3.10
GLTF_VALIDATOR_STAMP   := build/node/.gltf-validator-$(GLTF_VALIDATOR_VERSION)
.PHONY: gltf-validator
setup: gltf-validator
gltf-validator: $(GLTF_VALIDATOR_STAMP)
$(GLTF_VALIDATOR_STAMP):
	@command -v node >/dev/null 2>&1 && command -v npm >/dev/null 2>&1 || \
	  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
	    nodejs npm >/dev/null; }
	@npm install --prefix build/node --no-audit --no-fund --no-save --loglevel=error \
	  gltf-validator@$(GLTF_VALIDATOR_VERSION) >/dev/null
	@touch $@

# Debian packages: SANE's scanimage/libsane (+ headers for python-sane), libusb for
# pyusb, QEMU, a static busybox and udev for the lamp controller's VM test (tests/acquisition/qemu/), OpenEXR's
# exrheader and exrinfo for tests/test_exr_tiles.py. Idempotent and quiet: apt runs only when one is missing.
SYSTEM_PKGS := sane-utils libsane1 libsane-dev libusb-1.0-0 python3-dev gcc qemu-system-x86 busybox-static udev openexr
system-deps:
	@dpkg -s $(SYSTEM_PKGS) >/dev/null 2>&1 || \
	  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
	    $(SYSTEM_PKGS) >/dev/null; }

$(STAMP): requirements.txt pyproject.toml | system-deps
	@$(PYTHON) -c 'import ensurepip, venv' 2>/dev/null || \
	  (apt-get update -qq && apt-get install -y -qq python3-venv)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -r requirements.txt
	$(BIN)/pip install -q --no-deps -e .
	touch $(STAMP)

# The main job: a two-material print rendered in Cycles under the three-light scanner, reconstructed
# with every method, relit beside the truth under three novel suns (≈ 1 min). `glossscan demo` is
# the same chain on the core's own forward model (seconds).
run: setup
	$(BIN)/python render_scripts/validate.py --out out/demo --cases print --geometries three-light --size 256

test: setup
	$(BIN)/python -m pytest -q

bench-diligent: setup
	$(BIN)/python benchmarks/diligent.py

# GlossScan's photometric stereo beside the RobustPhotometricStereo code on DiLiGenT (needs
# GLOSSSCAN_DILIGENT and GLOSSSCAN_PEER_RPS; makes the peer's own venv in out/peer-venv once).
bench-peer: setup
	$(BIN)/python benchmarks/peer.py

bench-speed: setup
	$(BIN)/python benchmarks/speed.py

# Peak memory of reconstruct on an A4 sheet at 600 dpi and an A3 sheet at 1200 dpi (6 GB of passes in out/bench-a4)
.PHONY: bench-memory
bench-memory: setup
	$(BIN)/python benchmarks/memory.py

# Two-lamp photometric stereo and shape from shading in bands beside the sheet held whole (docs/benchmarks.md)
.PHONY: bench-bands
bench-bands: setup
	$(BIN)/python benchmarks/bands.py

# glossscan batch on a LocalCluster of this machine: sheets per hour (docs/batch.md#throughput)
.PHONY: bench-batch
bench-batch: setup
	$(BIN)/python benchmarks/batch.py

# The paper's §5 simulation study: out/simulation/report.md and its figures.
simulate: setup
	$(BIN)/glossscan simulate --out out/simulation --seed 0 --force

# Cycles validation suite: six sheets × four scanner geometries, report in out/validate/
validate: setup
	$(BIN)/python render_scripts/validate.py --out out/validate

# Procedural corpus: 48 seeded sheets × four geometries, tuning and checking halves; report in out/corpus/
corpus: setup
	$(BIN)/python render_scripts/corpus.py --out out/corpus --jobs 2 --relight three-light

# Blender extension: per-platform zips with bundled wheels in dist/, validated
extension: setup
	$(BIN)/python tools/build_extension.py --out dist

# re-fit the σ, k → Principled BSDF constants of glossscan_core/microfacet.py in Cycles
fit-principled: setup
	$(BIN)/python render_scripts/fit_principled_mapping.py

# The measured figures of README.md and docs/: run the measuring scripts, copy their results files
# into docs/results/, then regenerate every marked block from them (tools/docs_figures.py).
# ONLY=demo,suite,study,diligent,peer,speed,colour,hostile,corpus,exact-material,blender-pictures runs some of them (the suite renders for tens of minutes);
# diligent is skipped unless GLOSSSCAN_DILIGENT is set, peer unless GLOSSSCAN_PEER_RPS is too. `tools/docs_figures.py --check` compares.
docs-figures: setup
	$(BIN)/python tools/docs_figures.py measure $(if $(ONLY),--only $(ONLY))
	$(BIN)/python tools/docs_figures.py render

clean:
	rm -rf $(VENV) out
