"""hrudder_core: Hopfield-RUDDER reward redistribution without ROS.

One wing per concern, dependencies pointing one way (online -> models -> envs):

* ``envs``: the key-chest environment; ``datasets``, ``scoring``, ``seeding``
  beside it (episodes, q* and rr_score, seeds from names);
* ``models``: eq. 1 memory, histories, Hopfield-RUDDER, LSTM-RUDDER, training,
  the family registry;
* ``online``: the per-step redistributor, its store, retraining, checkpoints;
* ``evaluation`` and ``bags``: the paper's protocol and tables, recordings;
  never imported by the step path;
* thin CLIs: ``evaluate``, ``train``, ``bag``, ``plot``.
"""

__version__ = "0.1.0"

# Importing the package registers the 16 key-chest versions with gymnasium.
from hrudder_core import envs as _envs  # noqa: E402,F401
