"""Studies built on the harness: simulation-based calibration (:mod:`kdbirl.studies.sbc`)
and exact reference posteriors for tabular problems (:mod:`kdbirl.studies.reference`)."""
