"""Figures, by what they show: one run of a servo (:mod:`.servo`) or of a circuit
(:mod:`.circuit`), a Monte-Carlo study (:mod:`.study`), the report of ``ehpy reproduce``
(:mod:`.paper`). Each model names its run figure (``Model.plot``); importing this package does
not import matplotlib, its modules do."""
