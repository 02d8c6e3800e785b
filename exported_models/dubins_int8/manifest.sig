{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "37f0002be74a5eb987f69213040dd1d4c54284c57f4f55e488d883663e407081",
  "key_id": "8ab435ed14df16e0",
  "signature": "6HtOJf9KcKOvOJKJIT/fXBjgkvslvSMHCYxPx/5UjfIIyZI9y0ObkQlU0dERb68W2MRiElUWykP0j6VQD6WqAg=="
}
