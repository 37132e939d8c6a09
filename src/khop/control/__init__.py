"""Control: agent models, task laws, observer gains and the bounds they meet.

* :mod:`~khop.control.dynamics`: agent models (``f``, ``A``, ``l_f``).
* :mod:`~khop.control.controllers` and :mod:`~khop.control.objectives`: the
  task laws (consensus, formation, flocking) and their objective errors;
  :mod:`~khop.control.task_terms`: how the laws' sums are formed, one
  difference per task edge in a fixed order (exactly 0 at agreement).
* :mod:`~khop.control.design`: the gains of Lemma 3 and Theorems 1-2, and the time bounds.
* :mod:`~khop.control.stability`: step-size bounds of the explicit steps.
* :mod:`~khop.control.observer`: the two observers' right-hand sides, in difference form.
* :mod:`~khop.control.agent`: one agent's observer and law, from what it holds.
"""
