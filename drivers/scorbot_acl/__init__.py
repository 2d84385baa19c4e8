"""Scorbot-ER IX ACL dialect (sans-I/O) and an asyncio driver over pyserial."""
