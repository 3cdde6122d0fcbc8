"""Request and response schemas of the API (pydantic 2): *Create bodies, *Public records, paginated lists."""
