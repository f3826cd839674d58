"""Foxglove views of a flight: one message builder (:mod:`mavform.view.scene`), written to
MCAP by ``mavform export`` (:mod:`mavform.analysis.export`) and streamed live by the
SDK's WebSocket server (:mod:`mavform.view.live`). Topics: ``docs/live.md``."""
