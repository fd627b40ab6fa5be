"""``ems export``: a trained policy for use outside Python (:mod:`~experiments.export.policy`: CSV, a C header,
ONNX), and the text that is safe in generated C (:mod:`~experiments.export.c_text`)."""
