"""MAVLink transport layer: codec use, sans-I/O endpoints, clocks, link fault models, drivers."""
