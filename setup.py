"""Builds the optional C accelerators: the MAST sensor networks' (flowdrone_app/sensing/_mast_net.c), the
flight log's number formatting (flowdrone_app/runtime/_log_format.c) and the simulator's
(sim/_sim_kernel.c: the onboard physics step and the synthetic MAST).

Everything else about the package is in pyproject.toml. Where no C compiler is found the build goes on
without them (``optional=True``) and the Python / numpy implementations run: the same results (the
physics step bit for bit, the networks and the synthetic MAST to rounding), slower per tick.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "flowdrone_app.sensing._mast_net",
            ["flowdrone_app/sensing/_mast_net.c"],
            depends=["flowdrone_app/sensing/_mast_net_pass.h"],
            extra_compile_args=["-O3", "-std=gnu11"],
            optional=True,
        ),
        Extension(
            "flowdrone_app.runtime._log_format",
            ["flowdrone_app/runtime/_log_format.c"],
            extra_compile_args=["-O2", "-std=gnu11"],
            optional=True,
        ),
        Extension(
            "sim._sim_kernel",
            ["sim/_sim_kernel.c"],
            # no fused multiply-add: the onboard step must round as Python's floats do, op by op
            extra_compile_args=["-O2", "-std=gnu11", "-ffp-contract=off"],
            optional=True,
        ),
    ]
)
