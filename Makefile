# smarttrack — the two commands a newcomer needs are `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: setup test demo bench soak lint figures clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check .

demo: $(STAMP)
	$(PY) -m smarttrack.client.demo --out out/demo

bench: $(STAMP)
	$(PY) -m smarttrack.client.bench

soak: $(STAMP)
	$(PY) -m smarttrack.client.main soak --duration-s 1800 --rate 1 --out out/soak

figures: $(STAMP)
	$(PY) -m smarttrack.client.main figures --out docs/figures

clean:
	rm -rf out .pytest_cache
