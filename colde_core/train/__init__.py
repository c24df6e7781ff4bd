"""Training (torch only): the ColDE networks, the paper's losses and masks, the three-stage
schedule and the ``colde-train`` command. Nothing outside training imports this package
(the ONNX exporter takes its networks as plain torch modules)."""
