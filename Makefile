# Two set-up commands (see README): `make demo` runs the main job, `make test` the tests.
# Each creates its own virtual environment in .venv from this project's files alone.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out

.PHONY: install demo test test-slow test-all bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

install: $(BIN)/.installed

demo: install
	@mkdir -p $(OUT)
	$(BIN)/rtcore demo --out $(OUT)

test: install
	$(BIN)/pytest -q -m "not slow"

test-slow: install
	$(BIN)/pytest -q -m slow -rs || [ $$? -eq 5 ]   # 5: no test selected

test-all: install
	$(BIN)/pytest -q -rs

bench: install
	$(BIN)/rtcore bench --duration 60 --plot $(OUT)/bench.png

clean:
	rm -rf $(VENV) $(OUT) build *.egg-info .pytest_cache
