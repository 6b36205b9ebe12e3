"""Build of the optional compiled merge loop (everything else is in pyproject.toml).

``segxfer._agglomerate`` (segxfer/_agglomerate.c) is the Eqs. 2-4 merge loop of
:func:`segxfer.hierarchical.agglomerate` in C, against the stable ABI (one build for
every CPython >= 3.11, no numpy headers). ``optional=True``: on a machine without a
C compiler or Python headers the build warns and the install goes on, and
``agglomerate`` uses its pure-Python reference (logged once).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "segxfer._agglomerate",
            sources=["segxfer/_agglomerate.c"],
            py_limited_api=True,
            optional=True,
        )
    ],
    options={"bdist_wheel": {"py_limited_api": "cp311"}},
)
