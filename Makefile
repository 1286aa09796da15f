# smarttrack — the two commands a newcomer needs are `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: setup upgrade constraints test test-fast demo bench bench-igtl interop attack soak chaos-soak router coldstart fanout lint figures certs clean

setup: $(STAMP)

# The exact versions tested (constraints.txt), within the ranges pyproject.toml declares.
$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

# The newest versions pyproject.toml's ranges allow, ignoring constraints.txt; then `make test` and, when it
# passes, `make constraints` records them (README "Development").
upgrade:
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet --upgrade --upgrade-strategy eager -e '.[test]'
	touch $(STAMP)

# Writes the venv's versions into constraints.txt, keeping its comment header.
constraints: $(STAMP)
	{ grep '^#' constraints.txt; $(PY) -m pip freeze --exclude-editable; } > constraints.txt.new
	mv constraints.txt.new constraints.txt

# Every test, in two runs: what needs no Zenoh session on two pytest-xdist workers (as test-fast), then the
# Zenoh, server and client-process tests one at a time, since they run at a scanner's pace and measure it.
# pytest exits 5 when it collected nothing: that fails the target, with a word why.
test: $(STAMP)
	@OMP_NUM_THREADS=1 $(PY) -m pytest -q -m "not zenoh" -n 2 --dist loadfile; offline=$$?; \
	$(PY) -m pytest -q -m zenoh; live=$$?; \
	for rc in $$offline $$live; do \
	  if [ $$rc -eq 5 ]; then echo "make test: a pytest run collected no tests" >&2; fi; \
	done; \
	if [ $$offline -ne 0 ]; then exit $$offline; fi; exit $$live

# The quick loop while editing (under a minute on 2 cores): no Zenoh sessions, no server/router/client processes,
# nothing marked slow. `make test` (CI) still runs everything. Two pytest-xdist workers, a whole file to each (its
# module fixtures built once), finufft single-threaded in each so that the two do not spin against each other.
test-fast: $(STAMP)
	@OMP_NUM_THREADS=1 $(PY) -m pytest -q -m "not slow and not zenoh" -n 2 --dist loadfile; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test-fast: pytest collected no tests" >&2; fi; exit $$rc

# Fresh servers meeting the paper protocol: an empty cache (cold), then the cache it filled plus --prepare
# (warm); header then lines at once, 128 frames in real time. A few minutes; prints the goals met or missed.
coldstart: $(STAMP)
	$(PY) -m smarttrack.client.main soak --cold-start --scenario spheres-linear --frames 128 --starts cold,warm --config configs/spheres.toml --out out/coldstart

# A healthy subscriber's poses while each kind of stalled subscriber (blocking callback, undrained FIFO,
# SIGSTOP, dead link, status flood) is attached for 60 s; paper protocol in real time. About 7 minutes.
fanout: $(STAMP)
	$(PY) -m smarttrack.client.main bench-fanout --duration-s 60 --frames 128 --out out/fanout

# Style and types: ruff on the tree, mypy on protocol/, pipelines/ and server/ (.ci/run and the pre-commit hooks too).
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	.ci/mypy

demo: $(STAMP)
	$(PY) -m smarttrack.client.demo --out out/demo

bench: $(STAMP)
	$(PY) -m smarttrack.client.bench

# A real server under resource attacks (headerless 16 MiB lines, 15 scanner ids, a header at the protocol's
# limits, 30 measurements): RSS before/after/peak, alive or not, the events raised. A few minutes.
attack: $(STAMP)
	$(PY) -m smarttrack.client.attack_bench

# The latency the OpenIGTLink bridge adds (Zenoh pose received -> TRANSFORM written): p50/p99, goal p99 <= 2 ms.
bench-igtl: $(STAMP)
	$(PY) -m smarttrack.client.igtl_bench

# The bridge against the reference C++ OpenIGTLink library: installs it when missing (Debian packages, as root),
# builds the clients in tests/interop/ and runs their test, where a missing library fails instead of skipping.
# About a minute (the install adds about a minute on a fresh machine).
INTEROP_BUILD := build/interop
interop: $(STAMP)
	@dpkg -s libopenigtlink-dev openigtlink-examples cmake g++ >/dev/null 2>&1 || \
	  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libopenigtlink-dev \
	    openigtlink-examples cmake g++; }
	cmake -S tests/interop -B $(INTEROP_BUILD) -DCMAKE_BUILD_TYPE=Release
	cmake --build $(INTEROP_BUILD) -j2
	SMARTTRACK_INTEROP=1 SMARTTRACK_INTEROP_BUILD=$(abspath $(INTEROP_BUILD)) $(PY) -m pytest -q tests/test_igtl_interop.py

soak: $(STAMP)
	$(PY) -m smarttrack.client.main soak --scenario spheres-linear --duration-s 1800 --rate 1 --out out/soak --spawn-server --config configs/spheres.toml

# 30 min of real-time streaming through smart-router with random faults (kills, stalls, header changes,
# floods, bursts, line drops/duplicates/reorders); DURATION_S=180 for a short run. See server/README.md.
DURATION_S ?= 1800
chaos-soak: $(STAMP)
	$(PY) -m smarttrack.client.main chaos-soak --duration-s $(DURATION_S) --config spheres --out out/chaos

# The production topology's router on tcp/127.0.0.1:7447; start smart-server with --mode peer -e tcp/127.0.0.1:7447.
router: $(STAMP)
	$(PY) -m smarttrack.transport.router

figures: $(STAMP)
	$(PY) -m smarttrack.client.main figures --out docs/figures

# The secure profile's site directory: a CA, router and principal certificates, passwords, the ACL and one
# Zenoh file per principal (README "Security"). SITE, SCANNERS, NAVIGATION and HOSTS override the defaults;
# INSTALL_DIR=/site writes the files' paths as they will be where the site is mounted (a container).
SITE ?= out/secure
SCANNERS ?= scanner-1
NAVIGATION ?= navigation-1
HOSTS ?= localhost 127.0.0.1
certs: $(STAMP)
	$(PY) -m smarttrack.client.main secure-site --out $(SITE) $(addprefix --scanner ,$(SCANNERS)) \
		$(addprefix --navigation ,$(NAVIGATION)) $(addprefix --host ,$(HOSTS)) \
		$(if $(INSTALL_DIR),--install-dir $(INSTALL_DIR))

clean:
	rm -rf out .pytest_cache
