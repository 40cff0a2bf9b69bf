"""Figures (:mod:`riskmm.report.figures`), tables and JSON (:mod:`riskmm.report.tables`) and the
demo's report text (:mod:`riskmm.report.demo_report`)."""
