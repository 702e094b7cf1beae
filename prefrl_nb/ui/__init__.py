"""The notebook UI: the labelling panel, its clip-pair widget (front end in ``static/``) and
the plots. The only layer that imports ipywidgets; nothing below imports it."""
