"""Transcriptions of the problem (convex SOCP, IPOPT NLP, linear baseline) and their solver loops."""
