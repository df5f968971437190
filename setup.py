"""The optional compiled physics kernel (sitl/physics/_kernel.c); everything else is in pyproject.toml.

`optional=True`: without a C compiler the install goes on without it and the simulator runs the Python kernel
(`World.kernel` says which). No floating-point contraction, so the C kernel rounds as Python does.
UAM_BUILD_KERNEL=0 in the environment skips it: `deploy/install.sh` sets it on the Pi, which runs the companion only
(the kernel is the simulator's), so nothing compiles there."""

import os

from setuptools import Extension, setup

KERNEL = Extension(
    "sitl.physics._kernel",
    ["sitl/physics/_kernel.c"],
    extra_compile_args=["-O2", "-ffp-contract=off"],
    optional=True,
)

setup(ext_modules=[] if os.environ.get("UAM_BUILD_KERNEL", "1") == "0" else [KERNEL])
