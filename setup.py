"""Builds the optional C accelerator of the MAST sensor networks (flowdrone_app/sensing/_mast_net.c).

Everything else about the package is in pyproject.toml. Where no C compiler is found the build goes on
without it (``optional=True``) and the numpy implementation runs: same results, slower per tick.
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
        )
    ]
)
