"""The projkin lab: a Viser front end over the projkin library (``python -m app``).

The lab imports projkin; projkin never imports the lab (nor Viser).
"""
