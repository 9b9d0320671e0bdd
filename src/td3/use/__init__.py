"""Using what a run wrote: load and the policy callable (``policy``), evaluation (``evaluate``), video,
plots, export (ONNX and npz) and statistics over seeds (``stats``)."""
