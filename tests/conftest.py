"""Hypothesis profiles: CI (CI=true) runs the same derandomized examples every time, so a
submission's result does not depend on the luck of the draw; a developer's run explores new
examples (and keeps the failures it finds in .hypothesis/)."""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
