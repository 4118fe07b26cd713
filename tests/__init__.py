"""The test suite; `pytest tests` from the checkout runs it against the installed pbfcli."""
