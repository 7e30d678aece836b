# The two commands a newcomer needs: `make run` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# The matrices here are 4x4 to 100x100: OpenBLAS threads only add latency (10x on expm).
export OPENBLAS_NUM_THREADS ?= 1
export OMP_NUM_THREADS ?= 1

.PHONY: run test test-vcan bench mutate lint clean constraints

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,bench,campaign,hil]' -c constraints.txt
	touch $(STAMP)

run: $(STAMP)
	$(PY) -m dbc.selfcheck
	$(PY) -m hil paper --out out/paper

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest

# the SocketCAN tests (-m socketcan) in a QEMU VM whose kernel has vcan0; needs root, and
# installs QEMU, a Debian kernel, can-utils and virtme-ng when they are missing
test-vcan: $(STAMP)
	$(PY) -m tools.vcan_vm

bench: $(STAMP)
	$(PY) -m tools.qp_bench
	# the tubesteer QP in closed loop on the six paper scenarios, DAQP and OSQP
	$(PY) -m tools.lookahead_bench
	$(PY) -m tools.loop_bench
	# what authenticating SteeringCommand costs per frame, each side (dbc/secoc.py)
	$(PY) -m tools.secoc_bench
	# 100 runs of the 11 s scenario on 1 and on 2 worker processes (hil campaign)
	$(PY) -m tools.campaign_bench
	# the same loop holding a PM QoS request (needs root; see controller/node/cpu_latency.py)
	$(PY) -m tools.loop_bench --cpu-latency-us 0 --json bench/loop_cpu_latency.json
	# instructions per latency window, the host-independent measure (needs valgrind)
	-$(PY) -m tools.window_count

# mutation testing of the safety code: the limiter, the codec's, E2E and SecOC checks, the
# EPS's acceptance (about 10 minutes on 2 cores; docs/mutation.md)
mutate: $(STAMP)
	$(PY) -m tools.mutate

# the versions the tests passed with, for an install that repeats them (pip install -c)
constraints: $(STAMP)
	{ echo '# made by make constraints: the versions make test passed with (pip install -c)'; \
	  $(PY) -m pip freeze --exclude-editable | grep -v '^-e '; } > constraints.txt

lint: $(STAMP)
	$(PY) -m ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
