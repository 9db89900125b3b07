# dillo: the two commands a newcomer needs are `make demo` and `make test`.
# Everything is fetched from the package registries by name into $(DILLO_CACHE), checksummed, once.

CARGO ?= cargo
export DILLO_CACHE ?= $(CURDIR)/.cache/dillo
export MUJOCO_DYNAMIC_LINK_DIR ?= $(DILLO_CACHE)/mujoco-3.17.0/lib
# Threads for candle and rayon; CI sets 1 (the pool collapses when cores are shared).
export DILLO_THREADS ?= 2
# Python with pyarrow (made by the set-up) for the dataset interoperability test.
export DILLO_PYTHON ?= $(DILLO_CACHE)/pyvenv/bin/python

FIXTURE ?= ../shared/fixtures/metaworld-parity/metaworld317_scripted_10ep.txt.xz
TASKS := drawer-open-v3 soccer-v3 sweep-into-v3

.PHONY: setup build demo demo-scratch test test-libero lint fmt bench-sim

## setup: fetch MuJoCo 3.17.0, MetaWorld 3.1.1 assets and the Gemma-3 270M weights (idempotent)
setup:
	scripts/setup.sh all

build: setup
	$(CARGO) build --release -p dillo-cli

## demo: the main job: describe-then-act on $(TASK) with the shipped policy, critic and student (dillo demo --help)
TASK ?= drawer-open-v3
demo: build
	./target/release/dillo demo --task $(TASK) $(DEMO_ARGS)

## demo-scratch: the same, every stage (policy, data, student) made here first (about an hour on 2 cores)
demo-scratch: build
	./target/release/dillo demo --task $(TASK) --from-scratch $(DEMO_ARGS)

## test: the whole test suite (what CI runs)
test: setup
	$(CARGO) fmt --all -- --check
	RAYON_NUM_THREADS=$(DILLO_THREADS) $(CARGO) test --workspace

## test-libero: the LIBERO bridge against the real LIBERO (sets up its 2.1 GB venv once; not in `make test`)
test-libero: setup
	scripts/setup.sh libero
	$(CARGO) test --workspace --test libero -- --ignored --test-threads 1

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

fmt:
	$(CARGO) fmt --all

bench-sim: build
	@for t in $(TASKS); do ./target/release/dillo sim bench --task $$t --steps 20000; done
