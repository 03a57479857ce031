# One entry point. Every target installs what it needs first (idempotent, seconds when done).
SHELL := /bin/bash
export PATH := $(HOME)/.cargo/bin:$(PATH)
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
PYTHON := .venv/bin/python
CARGO_RELEASE := cargo build --release --bin vla-rl

.PHONY: setup libero tf-reference build run test lint bench clean-venv

setup:
	@bash scripts/setup.sh

## The real LIBERO benchmark for vla_rl_envs.libero (envs/README.md, "Real LIBERO"); seconds when done.
libero: setup
	@bash scripts/setup_libero.sh

## Optional: TensorFlow as the reference of the OpenVLA LIBERO image, for envs/tests/test_openvla_image.py's
## parity tests (skipped without it; not part of `make test`: 274 MB download, 1.3 GB, ~1 min).
tf-reference: setup
	@bash scripts/setup_tf_reference.sh

build: setup
	@$(CARGO_RELEASE)

## The main job on the built-in defaults.
run: build
	@target/release/vla-rl --resume

## Every test: formatting and lints, the Rust tests (unit, integration, parity), the Python envs.
## The tests run several vla-rl processes at once on few cores: OpenMP's default busy-wait makes
## them spin against one another (tests/reliability.rs took 419 s without it in a fresh-clone
## `make test` on 2 cores, 129 s with it).
test: setup libero
	cargo fmt --all -- --check
	cargo clippy --release --workspace --all-targets -- -D warnings
	OMP_WAIT_POLICY=PASSIVE cargo test --release --workspace
	$(PYTHON) -m pytest -q envs/tests

lint: setup
	cargo fmt --all -- --check
	cargo clippy --release --workspace --all-targets -- -D warnings

## Every benchmark (rollout vs the PyTorch/gymnasium baseline, decode, PPO update, envs); writes
## docs/BENCHMARKS.md (scripts/bench.sh; ~10 min on 2 cores; run on an idle machine).
bench: build
	@bash scripts/bench.sh docs/BENCHMARKS.md

## Drop this clone's thin venv (the cached environment under ~/.cache/vla-rl stays).
clean-venv:
	rm -rf .venv
