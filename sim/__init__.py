"""The bundled simulator: pybullet quadrotor, drag, wind and gusts, and the PX4 onboard rate loop.

Depends only on the pure core of ``flowdrone_app`` (layers 1-2), never on its runtime or edges.
"""
