"""meshimp control package."""

import geometry.kernel_cache  # noqa: F401 - before any kernel here is defined
