"""Test-wide JAX settings (as diffrax/equinox do): float64, and rank promotion raises so that
frequency x channel x batch shapes can never broadcast silently."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
