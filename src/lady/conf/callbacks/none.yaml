# No callbacks (debugging).
