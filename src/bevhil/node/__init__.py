"""The ECU node: DBC mapping, bit fields and end-to-end protection of bevhil's CAN frames."""
