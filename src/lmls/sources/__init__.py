"""Where demonstrations come from: scripted experts in simulation (collect), recordings on disk (the
importers) and camera poses by structure from motion."""
