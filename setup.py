"""The optional compiled physics kernel (sitl/physics/_kernel.c); everything else is in pyproject.toml.

`optional=True`: without a C compiler the install goes on without it and the simulator runs the Python kernel
(`World.kernel` says which). No floating-point contraction, so the C kernel rounds as Python does."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "sitl.physics._kernel",
            ["sitl/physics/_kernel.c"],
            extra_compile_args=["-O2", "-ffp-contract=off"],
            optional=True,
        )
    ]
)
