"""Orchestration and study tools: launching, batch runs, sweeps, plots, benchmarks."""
