"""The studies as plain data: the sweeps, their default values, the files each study writes.

No numpy here, so that the command line's parser (:mod:`khop.cli.parser`)
offers the sweeps and shows their defaults without importing the numeric
stack.  :mod:`khop.studies.sweeps`, :mod:`khop.studies.dt` and
:mod:`khop.studies.compare` run the studies and write these files.

Every name here begins with ``compare`` or ``study``: the rule by which a
run's folder recognises, and keeps, the other outputs written in it
(:func:`khop.results.folder.names_another_output`).
"""

from __future__ import annotations

__all__ = ["COMPARE_JSON", "DEFAULT_VALUES", "DELAY_KEYS", "SWEEPS", "study_stem"]

#: What each sweep (``khop study <name>``) varies, in words, for help texts and reports.
SWEEPS = {
    "delay": "channel delay [s]",
    "loss": "probability that a message is lost",
    "noise": "std of the noise on relayed states",
    "disturbance": "disturbance amplitude",
}
#: The default values of each sweep (0 first: the paper's perfect world).
DEFAULT_VALUES = {
    "delay": (0.0, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1),
    "loss": (0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9),
    "noise": (0.0, 1e-4, 1e-3, 1e-2, 1e-1),
    "disturbance": (0.0, 0.01, 0.03, 0.1, 0.3, 1.0),
}
#: ``on`` of a delay sweep: which ``[communication]`` delays take the value.
DELAY_KEYS = {
    "relay": ("relay_delay",),
    "estimate": ("estimate_delay",),
    "state": ("state_delay",),
    "all": ("relay_delay", "estimate_delay", "state_delay"),
}

#: ``khop compare``'s data (:meth:`khop.studies.compare.Comparison.save`).
COMPARE_JSON = "compare.json"


def study_stem(study: str) -> str:
    """The name, without its suffix, of a study's ``.json`` and ``.png``.

    ``study_dt`` for ``khop study dt``, ``study_<sweep>`` for a sweep.
    """
    return f"study_{study}"
