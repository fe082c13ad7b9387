# Two commands do everything on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= out/demo
PYTEST_ARGS ?=

.PHONY: install demo test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip wheel
	# numpy and wheel first: `facereg data sample` may prepare the menpo3d sdist with pip.
	$(BIN)/pip install --quiet numpy wheel
	$(BIN)/pip install --quiet -e '.[test]'
	# espeak-ng (Debian package) for `facereg speak`; everything else works without it.
	-tools/install_speech_deps.sh
	touch $(STAMP)

install: $(STAMP)

# Without ../shared, the ICT-FaceKit model and the .fap samples are fetched from upstream into the
# cache first (pinned, checked, resumable); offline, the demo skips the steps that need them.
# (facereg.paths.find_data: where the library, the demo and the tests look, ../shared then the cache)
HAVE = $(BIN)/python -c "import sys; from facereg.paths import find_data; sys.exit(find_data(sys.argv[1]) is None)"
demo: $(STAMP)
	@$(HAVE) ict || $(BIN)/facereg data ict || echo "demo: going on without the ICT-FaceKit model"
	@$(HAVE) fap-samples || $(BIN)/facereg data fap-samples || echo "demo: going on without the .fap samples"
	$(BIN)/python -m facereg.demo --out $(OUT)

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: $(STAMP)
	for script in bench/*.py; do $(BIN)/python $$script || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache
