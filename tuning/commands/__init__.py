"""The subcommands that need the tuning NLP: ``tune`` and ``reproduce-paper``.

They live here, beside the NLP, so that ``backstep`` never imports ``tuning`` (the
brief's one direction). The ``backstep`` command line finds them through the entry-point
group ``backstep.commands`` (``pyproject.toml``); each module has ``register(sub)``.
"""
