"""Wind sensing with the MAST: the hot-wire model, sensor models, and the in-loop wind estimator."""
