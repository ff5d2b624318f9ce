"""``labrig app``: a local web app for the pigment basis and the translucency edit (docs/app.md)."""
