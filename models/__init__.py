"""What a user describes — densities, grids, systems — validated and turned into ``ocp`` objects.

Every malformed input is refused here with a message that names the field (pydantic turns
``ValueError`` into a 422 with its location); over-limit sizes raise
:class:`models.limits.LimitExceeded`, which the service answers with 413.
"""
