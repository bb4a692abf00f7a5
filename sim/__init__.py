"""The bundled simulator: pybullet quadrotor, drag, wind and gusts, the PX4 onboard rate loop and mixer,
the synthetic MAST and tunnel, the PX4-like MAVLink vehicle, the training env, twin and trainers.

Layer 3 of docs/ARCHITECTURE.md, beside the backends: it imports ``flowdrone_app``'s core, configuration,
models and backends only, never its runtime or edges (``tests/test_layers.py``).
"""
