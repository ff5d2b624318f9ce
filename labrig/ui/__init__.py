"""The roof: what a person uses (the command line, the demo, the HTML report and its figures).

It imports everything below it (the core and archive, drivers, analysis, pipeline, protocols and the
simulator, openly); nothing below imports it. ``labrig.ui.cli`` and ``labrig.ui.demo`` remain as aliases of
``labrig.ui.cli`` and ``labrig.ui.demo`` for the paths people already use.
"""
