"""quadd — the onboard flight daemon of a small indoor quadrotor.

After Grzonka, Grisetti and Burgard, *Autonomous Indoors Navigation using a Small-Size
Quadrotor* (2008). See the README for the data flow and ``docs/design.md`` for the shape.
"""

__version__ = "0.1.0"
