"""The network's grid, defined once: every module of the runtime takes these from here."""

from __future__ import annotations

#: The network input must be a multiple of this on each side (1/4 features halved three times).
SIZE_MULTIPLE = 32
#: The depth map is at 1/DEPTH_SCALE of the network input (its pixel ``u`` is the input's ``4 u``).
DEPTH_SCALE = 4
#: MVSNet's number of depth hypotheses (D), the default wherever a plane count is not given.
DEFAULT_DEPTH_NUM = 192
