"""hrudder_core: Hopfield-RUDDER reward redistribution without ROS.

Modules, one idea each: ``envs.keychest`` (the environment), ``datasets``
(episodes, sampling, files), ``scoring`` (q*, rr_score), ``memory`` (eq. 1),
``history`` (eq. 4-5 and the alternatives), ``models`` (Hopfield-RUDDER and
LSTM-RUDDER), ``training`` and ``evaluate`` (the CLI).
"""

__version__ = "0.1.0"

# Importing the package registers the 16 key-chest versions with gymnasium.
from hrudder_core import envs as _envs  # noqa: E402,F401
