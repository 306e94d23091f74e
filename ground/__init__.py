"""The ground side: what receives, checks and stores the keyframes drones send (``edge-ground``).

Nothing here runs on the drone; it imports ``edge`` for the shared envelope, transports'
wire details, secrets and TLS, never the other way round (docs/architecture.md).
"""
