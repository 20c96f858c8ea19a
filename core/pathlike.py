"""``PathLike``, the one type of every path argument (standard library only, so the overlay code can use it)."""

import os
from typing import Union

PathLike = Union[str, os.PathLike]
