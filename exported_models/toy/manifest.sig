{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "de61d7b1d1b2e84036d6a2d70fb869798aa14b8292dbdb5926951e99bd0de055",
  "key_id": "ff91e6ed2f0be265",
  "signature": "IuTDNOZIH3ScrP4dE1EwE8LVGoB9RS0kZs2H8NG7ZgQY6g+T4emHtqayyJdX5qba2Kozzy12u/gQHs3A7x/aCw=="
}
