"""A module whose own import fails, as one with a missing dependency does."""

import vmnav_no_such_dependency  # noqa: F401


def make(name, ctx):  # type: ignore[no-untyped-def]
    raise AssertionError("never reached")
