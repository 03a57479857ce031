# One entry point. Every target installs what it needs first (idempotent, seconds when done).
SHELL := /bin/bash
export PATH := $(HOME)/.cargo/bin:$(PATH)
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
PYTHON := .venv/bin/python
CARGO_RELEASE := cargo build --release --bin vla-rl

.PHONY: setup libero build run test lint bench clean-venv

setup:
	@bash scripts/setup.sh

## The real LIBERO benchmark for vla_rl_envs.libero (envs/README.md, "Real LIBERO"); seconds when done.
libero: setup
	@bash scripts/setup_libero.sh

build: setup
	@$(CARGO_RELEASE)

## The main job on the built-in defaults.
run: build
	@target/release/vla-rl --resume

## Every test: formatting and lints, the Rust tests (unit, integration, parity), the Python envs.
test: setup libero
	cargo fmt --all -- --check
	cargo clippy --release --workspace --all-targets -- -D warnings
	cargo test --release --workspace
	$(PYTHON) -m pytest -q envs/tests

lint: setup
	cargo fmt --all -- --check
	cargo clippy --release --workspace --all-targets -- -D warnings

## The benchmarks whose figures are in docs/BENCHMARKS.md and docs/TRAINER.md (prints them; run on an idle machine).
bench: build
	target/release/vla-rl bench decode --configs tiny,small --batches 1,16,64
	target/release/vla-rl bench update --configs tiny --batches 64 --reps 5
	target/release/vla-rl envs bench --tasks tabletop_40 --workers 1 --envs 4 --steps 200
	target/release/vla-rl envs bench --tasks tabletop_40 --workers 2 --envs 4 --steps 200

## Drop this clone's thin venv (the cached environment under ~/.cache/vla-rl stays).
clean-venv:
	rm -rf .venv
