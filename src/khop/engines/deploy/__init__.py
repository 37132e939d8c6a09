"""Every agent its own process, talking only to its 1-hop neighbours over Zenoh.

* :mod:`khop.engines.deploy.wire`: the bytes of a message (a 32-byte header, float64
  values, a 16-byte HMAC tag).
* :mod:`khop.engines.deploy.plan_file`: one agent's plan as a self-describing file
  (JSON header, binary arrays, no pickle).
* :mod:`khop.engines.deploy.plan`: what one agent knows before the run (Assumption 2)
  and what flows on each link.
* :mod:`khop.engines.deploy.runtime`: one agent's closed loop, stepped from messages.
* :mod:`khop.engines.deploy.engine`: ``khop run --engine agents``, every runtime in
  one process: the reference a deployment equals bit for bit.
* :mod:`khop.engines.deploy.node`: ``khop agent``, one runtime over Zenoh.
* :mod:`khop.engines.deploy.launcher`: ``khop deploy``, one ``khop agent`` process per
  agent, merged into one run.

See ``docs/deploy.md``.  Nothing here imports Zenoh until an agent starts.
"""
