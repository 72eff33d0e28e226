"""Suite-wide settings: hypothesis runs derandomised under CI, so a CI run is repeatable; locally it
keeps exploring new examples (and saves failing ones in .hypothesis/)."""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
