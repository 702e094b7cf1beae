"""The notebook UI: the labelling panel (``panel``), its clip-pair widget (``clip_pair``, front
end in ``static/``), its status line and error area (``status``) and the plots (``plots``).
The only layer that imports ipywidgets; nothing below imports it."""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, ("panel", "clip_pair", "status", "plots"))
