# Every target does the set-up it needs first (idempotent, stamp files keyed on the inputs),
# then runs in the environment of tools/with-env.sh (venv + install space, DDS on loopback,
# a ROS_DOMAIN_ID of its own).
SHELL := /bin/bash
PYTEST_ARGS ?=
RUN_ARGS ?=
BENCH_ARGS ?=
SOAK_ARGS ?=
ENV := tools/with-env.sh

.PHONY: setup test run bench soak clean distclean

setup:
	@tools/setup.sh

test: setup
	@$(ENV) python -m pytest tests $(PYTEST_ARGS)

run: setup
	@$(ENV) python -m piezo_bringup.campaign $(RUN_ARGS)

bench: setup
	@$(ENV) python bench/bench.py $(BENCH_ARGS)

# endurance (about 20 minutes): bridge 10 min real time, a 1 h simulated experiment, 1000 experiments
soak: setup
	@$(ENV) python bench/soak.py $(SOAK_ARGS)

clean:
	rm -rf build install log .venv/.piezo-stamps/build

distclean:
	rm -rf build install log .venv results
