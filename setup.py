"""The compiled part of the build: the ray walk in C (``orchardmap._walk``).

Everything else is in pyproject.toml. The extension is optional: where it cannot be built,
``orchardmap.rays`` walks with numba instead (tests/test_rays.py fails in CI without it).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "orchardmap._walk",
            ["src/orchardmap/_walk.c"],
            # the numba walk's IEEE arithmetic to the bit: no fused multiply-adds, no
            # fast-math, int64 arithmetic that wraps; neither errno nor the floating-point
            # exception flags are read, so the ray set-up's square roots and branch-free
            # selects may be vectorised (these two change no value)
            extra_compile_args=["-O3", "-ffp-contract=off", "-fwrapv", "-fno-math-errno",
                                "-fno-trapping-math"],
            optional=True,
        )
    ]
)
