# One entry point. Every target installs what it needs first (idempotent, seconds when done).
SHELL := /bin/bash
export PATH := $(HOME)/.cargo/bin:$(PATH)
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
PYTHON := .venv/bin/python
CARGO_RELEASE := cargo build --release --bin vla-rl

.PHONY: setup build run test lint bench clean-venv

setup:
	@bash scripts/setup.sh

build: setup
	@$(CARGO_RELEASE)

## The main job on the built-in defaults.
run: build
	@target/release/vla-rl

## Every test: formatting and lints, the Rust tests (unit, integration, parity), the Python envs.
test: setup
	cargo fmt --all -- --check
	cargo clippy --release --workspace --all-targets -- -D warnings
	cargo test --release --workspace
	$(PYTHON) -m pytest -q envs/tests

lint: setup
	cargo fmt --all -- --check
	cargo clippy --release --workspace --all-targets -- -D warnings

bench: build
	@echo "benchmarks: see docs/BENCHMARKS.md"

## Drop this clone's thin venv (the cached environment under ~/.cache/vla-rl stays).
clean-venv:
	rm -rf .venv
