// The durability level of a SQLite connection (PRAGMA synchronous), apart
// from the SQLite layer, so that options structs can name it without
// including SQLite.
#ifndef METAADAPT_COMMON_SQLITE_SYNCHRONOUS_H_
#define METAADAPT_COMMON_SQLITE_SYNCHRONOUS_H_

namespace metaadapt::storage {

// NORMAL in WAL mode survives process crashes; FULL also power loss.
enum class Synchronous { kNormal, kFull };

}  // namespace metaadapt::storage

#endif  // METAADAPT_COMMON_SQLITE_SYNCHRONOUS_H_
