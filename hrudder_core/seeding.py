"""Seeds derived from names: every random stream of the project is a pure
function of what it is for.

    seed = int.from_bytes(SHA-256(json(parts))[:8], "little") >> 1     (63 bits)

so that a run, a retrain or a data set is reproducible from its description
alone, on any machine, with no global random state.  Both the evaluation
protocol and the online path draw their seeds here (the step path must not
import the evaluation protocol).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any


def derive_seed(*parts: Any) -> int:
    """A 63-bit seed from a stable hash of ``parts`` (JSON-encoded, keys sorted).

    Example:
        >>> derive_seed("run", 8, 0) == derive_seed("run", 8, 0)
        True
        >>> derive_seed("run", 8, 0) != derive_seed("run", 8, 1)
        True
        >>> 0 <= derive_seed("anything") < 2**63
        True
    """
    digest = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1
