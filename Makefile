# Two commands: `make demo` and `make test`. Each creates .venv when missing and installs what it needs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-all lint figures bench missions clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	# MAVProxy is a test-only third-party client; its wp module needs only pyserial beyond our deps
	$(BIN)/python -m pip install -q --no-deps 'mavproxy==1.8.75' && $(BIN)/python -m pip install -q pyserial
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/aoa-rescue run missions/demo.toml --simulate --out out/demo

missions: $(STAMP)
	for s in single-drf single-trf demo; do rm -rf missions/$$s; $(BIN)/plan-mission missions/$$s.toml --out missions/$$s || exit 1; done

# the default tier: lint, types and every test not marked slow (one of each path end to end, ≤ 5 min)
test: $(STAMP)
	$(BIN)/ruff check src tests sim
	$(BIN)/mypy src/aoa_rescue
	MPLBACKEND=Agg $(BIN)/python -m pytest -q

# the rest: the long flights, the 20-kill and 50 k-flood versions, both dialects, third-party peers
# (taky: a real TAK server for the TAK feed's test; rabbitmq-server: the second broker's, from Debian's
# packages when this user may install them, else those tests skip and say so)
test-all: $(STAMP)
	test -x $(BIN)/taky || $(BIN)/python -m pip install -q 'taky==0.10'
	test -x /usr/lib/rabbitmq/bin/rabbitmq-server || { [ "$$(id -u)" = 0 ] && DEBIAN_FRONTEND=noninteractive apt-get install -y -q rabbitmq-server >/dev/null; } || echo "rabbitmq-server not installed: the second broker's tests skip"
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -m slow

figures: $(STAMP)
	MPLBACKEND=Agg $(BIN)/aoa-rescue figures --out docs/figures

bench: $(STAMP)
	$(BIN)/python sim/bench_montecarlo.py
	$(BIN)/python sim/bench_link.py
	$(BIN)/python sim/bench_bus.py
	$(BIN)/python sim/bench_replan.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
