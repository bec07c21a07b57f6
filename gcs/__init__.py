"""Ground station: fleet bookkeeping, the neighbour-based formation law, references, mission, logs.

Talks to vehicles only through MAVLink (`protocol/`); it never imports `vehicle_sim`.
"""
