"""Scenario and suite files, their schema, scripted behaviours and the scenario library."""

from scenarios import library  # noqa: F401  (registers every scenario type, SUMO ones included)
