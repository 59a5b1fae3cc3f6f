"""Plant networks: Modbus TCP to the PLC, OPC UA for SCADA, GPIO inputs (see base.py for the seam)."""
