"""CARLA adapter: Bench2Drive / leaderboard-2.0 route files, and an r2se planner as a leaderboard agent.

* ``routes``: read route XML, Bench2Drive's ability of each route;
* ``convert``: CARLA world state -> r2se scenes, plans -> vehicle controls (no ``carla`` import);
* ``agent``: the leaderboard agent class (``get_entry_point``), glue over ``carla``.
"""
