"""The jobs the commands and the server run: the offline recording, the live session, an upload."""
