"""Simulator side: LIBERO env factory and observation adapter, rollouts, metrics and reports."""
