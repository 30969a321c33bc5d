"""Shared test setup: hypothesis profiles.

``quick`` (default) keeps the normal suite fast; ``thorough`` runs >= 1000 examples per property:
    pytest -m stability --hypothesis-profile=thorough
"""
from hypothesis import HealthCheck, settings

settings.register_profile("quick", max_examples=60, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("thorough", max_examples=1000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("quick")
