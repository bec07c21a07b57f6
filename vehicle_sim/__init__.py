"""Simulated quadrotor autopilots: fleet physics and control, PX4/ArduPilot MAVLink behaviour, hosts."""
