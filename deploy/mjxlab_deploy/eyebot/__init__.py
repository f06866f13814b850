"""EyeBot-8 lane-keeping runtime: the ``mjxlab-eyebot`` console script.

``runner`` is the command line (``python -m mjxlab_deploy.eyebot.runner``), ``loop`` the menu
and control loop, ``telemetry`` what a run records, ``shutdown`` signals and exit codes. None
is imported here, so that ``python -m`` runs the command-line module once, without a double import.
"""
