"""smarttrack.transport: the Zenoh session options and the signal handling shared by server and clients.

Imports only the standard library and zenoh, so that every command line, server or client, opens its
session and shuts down the same way.
"""
