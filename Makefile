# Two commands do everything on a fresh machine: `make demo` and `make test`. Each creates the
# virtual environment (.venv) and installs the project into it the first time, and again only
# when pyproject.toml changes.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
OUT    ?= out

.PHONY: venv sysdeps demo test experiment experiment-quick bench reliability clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@rm -f $(VENV)/.installed-*
	@touch $@

venv: $(STAMP)

# The multi-host tests (network namespaces) need nftables for random packet loss. As root on a
# Debian-like machine it is installed here when missing; elsewhere those tests skip with a reason.
sysdeps:
	@if [ "$$(id -u)" = 0 ] && ! command -v nft >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing nftables (for the network-fault tests)"; \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nftables >/dev/null 2>&1 || \
	    { apt-get update -qq >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nftables >/dev/null 2>&1; } || \
	    echo "nftables could not be installed: the packet-loss tests will skip"; \
	fi

# The main job: world, bridge and three Vision Agents as separate processes (Zenoh peer mode on
# 127.0.0.1), goals across all three views, a live status line and a summary (~5 minutes).
demo: venv
	$(VENV)/bin/odvs-sim demo --out $(OUT)/demo

test: venv sysdeps
	$(PY) -m pytest -q

# The paper-scale experiments behind docs/results.md (3686 s on 2 cores beside other work; results.md names its time).
experiment: venv
	$(VENV)/bin/odvs-agent experiment --size paper --out docs

# The paper's experiments at demo size (~1.5 minutes): results table, figures, a policy file.
experiment-quick: venv
	$(VENV)/bin/odvs-agent experiment --size demo --out $(OUT)/experiment

bench: venv
	$(PY) -m bench.learning_throughput

# Every fault, crash and hostile-input scenario of docs/reliability.md, with their measured figures
# printed (-s). They also run in `make test`. The network-fault tests need root.
# The long runs behind some rows are scripts, listed in docs/reliability.md (bench.netfault, bench.load,
# bench.soak).
reliability: venv sysdeps
	$(PY) -m pytest -q -s tests/test_system_control.py tests/test_bridge_process.py tests/test_udp_robot.py \
	    tests/test_ros2_zenoh.py tests/test_save_crash.py tests/test_fuzz_decoders.py tests/test_fuzz_configs.py \
	    tests/test_system_agents.py tests/test_netns_faults.py tests/test_hostile_peer.py tests/test_security.py \
	    tests/test_signed_push.py tests/test_record_trust.py tests/test_transport_limits.py tests/test_load_smoke.py

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
