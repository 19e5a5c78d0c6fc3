"""Instruments as rigid bodies: instances from masks and their 2-D motion (tool_chain, issue 13)."""
