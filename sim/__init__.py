"""The bundled vehicle: truth model, MAVLink simulator, and the paper's closed-loop scenarios."""
