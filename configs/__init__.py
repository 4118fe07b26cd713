"""The example scenes (installed as package data of pbfcli.configs; see pbfcli/examples.py)."""
