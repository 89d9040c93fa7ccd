"""Embedded ObjectGoal navigation world with Habitat's conventions (see scene.py for the model).

World modules: scene (data model + motion), floorplan (procedural houses), geodesic (navigable
islands, view points, distance fields), episodes (ObjectNav v1 datasets), metrics (Habitat
measures), expert (greedy geodesic follower). Sensors and the gymnasium Env build on these.
"""
